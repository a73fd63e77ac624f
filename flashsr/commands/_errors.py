"""What the verbs share: the argument and path checks of :mod:`flashsr.checks` (imported from here), and the
loaders and options that map a library's errors to :class:`~flashsr.errors.UsageError` (exit 2, nothing written)
with one line naming the option or file; ``flashsr.cli.main`` prints it (see :mod:`flashsr.errors`). Verbs validate
every argument first, then compute.
"""
from __future__ import annotations

import argparse
import contextlib
import os
from pathlib import Path
from typing import TYPE_CHECKING, Iterator

# the verbs import these from here, beside the loaders below
from flashsr.checks import (SCAN_FORMATS, check_at_least, check_columns, check_device, check_input,  # noqa: F401
                            check_not_input, check_out_dir, check_out_file, check_parents, check_results_dir,
                            load_sensor)
from flashsr.errors import UsageError, WorkError, first_line, one_line  # noqa: F401

if TYPE_CHECKING:
    from flashsr.infer import Upsampler
    from flashsr.sources import Capture


def load_capture(path: "str | Path", **kwargs) -> "Capture":
    """:func:`flashsr.sources.open_capture` (``sensor=``, ``metadata=``) with a capture that cannot be opened (no
    such file, truncated, not a pcap, no Ouster metadata, a Velodyne model the packets do not say) as a
    :class:`UsageError` naming the file."""
    from flashsr.sources import CaptureError, open_capture

    try:
        return open_capture(path, **kwargs)
    except CaptureError as e:
        raise UsageError(first_line(e)) from None


def load_upsampler(spec: str, **kwargs) -> "Upsampler":
    """:meth:`flashsr.infer.Upsampler.load` with every problem (no such file or model, not a checkpoint, an
    untrained registry model, a sensor the checkpoint was not trained for) as a :class:`UsageError` naming
    ``--model``."""
    from flashsr.infer import Upsampler

    try:
        return Upsampler.load(spec, **kwargs)
    except (ValueError, KeyError, OSError, TypeError) as e:
        raise UsageError(f"--model {spec}: {first_line(e)}") from None


def add_output_policy(p: argparse.ArgumentParser) -> None:
    """``--keep``, ``--ground-margin``, ``--ground-brackets``, ``--no-screen``, ``--placement`` and ``--range``: the
    output policy of :class:`flashsr.infer.Upsampler` (upsample, stream)."""
    from flashsr.confidence import GROUND_MARGIN_M
    from flashsr.infer import KEEP_CONFIDENT, PLACEMENTS

    p.add_argument("--keep", default="confident", metavar="POLICY",
                   help="predicted points emitted: 'confident' (default: confidence >= "
                        f"{KEEP_CONFIDENT}, agreeing with the interpolation, within the measured vertical field "
                        "of view and, for models with a ground margin, on the smoothest surfaces or near the "
                        "ground; chosen by the downstream odometry benchmark), a threshold in [0, 1], or 'all' "
                        "(every prediction)")
    p.add_argument("--ground-margin", default=None, metavar="M|none",
                   help="the 'confident' policy's ground band: off the smoothest surfaces emit only points less "
                        "than M metres above the scan's ground level; 'none': no bound (default: the model's, "
                        f"{GROUND_MARGIN_M} m, none for the shipped KITTI models)")
    p.add_argument("--ground-brackets", default=None, choices=("on", "off"),
                   help="'on': the 'confident' policy also emits the points between two measured ground points "
                        f"(both less than {GROUND_MARGIN_M} m above the ground level) that agree with the "
                        "interpolation, whatever their confidence (default: the model's, on for tulip_tiny and "
                        "tulip_tiny_os1-128)")
    p.add_argument("--no-screen", action="store_true",
                   help="leave out the model's point screen: the 'confident' policy then also emits the points "
                        "that the screen rates likely off the surface (flashsr.screen; models with one: "
                        "tulip_tiny_vlp16, tulip_tiny_os1-64)")
    p.add_argument("--placement", default=None, choices=PLACEMENTS,
                   help="where predicted points go: 'measured' (at the azimuth of the measured points above and "
                        "below them, where the sensor fired; default for every policy but 'all') or 'grid' (on "
                        "their pixel's direction, the image's inverse projection; default with --keep all)")
    p.add_argument("--range", nargs=2, type=float, default=None, metavar=("MIN", "MAX"),
                   help="emit predicted points from MIN to MAX metres (default: the model's training window, "
                        "2-80 m for the shipped models, else the sensor's own range, e.g. an Ouster's)")


def apply_output_policy(upsampler: "Upsampler", args: argparse.Namespace) -> None:
    """Set ``--keep``, ``--ground-margin``, ``--ground-brackets``, ``--no-screen``, ``--placement`` and ``--range`` on
    ``upsampler`` (whose setters check them); a value that does not fit is a :class:`UsageError`."""
    try:
        upsampler.keep = args.keep
    except ValueError as e:
        raise UsageError(f"--keep {args.keep}: {first_line(e)}") from None
    if args.ground_margin is not None:
        try:
            upsampler.ground_margin_m = None if args.ground_margin == "none" else float(args.ground_margin)
        except ValueError as e:
            raise UsageError(f"--ground-margin {args.ground_margin}: {first_line(e)}") from None
    if args.ground_brackets is not None:
        upsampler.ground_brackets = args.ground_brackets == "on"
    if args.no_screen:
        upsampler.screen = None
    upsampler.placement = args.placement
    if args.range is not None:
        try:
            upsampler.valid_range = args.range
        except ValueError as e:
            raise UsageError(f"--range: {first_line(e)}") from None


def add_threads(p: argparse.ArgumentParser, default_help: str = "torch's default: one per core") -> None:
    """``--threads N``: the CPU threads the model's own operations use (``torch.set_num_threads``)."""
    p.add_argument("--threads", type=int, default=None, metavar="N",
                   help=f"CPU threads for the model's operations (default: {default_help}; OMP_NUM_THREADS, "
                        "where set, is kept)")


@contextlib.contextmanager
def model_threads(args: argparse.Namespace, default: int | None = None) -> Iterator[int]:
    """Run the block with torch's intra-op threads set from ``--threads`` (else ``default``, unless
    ``OMP_NUM_THREADS`` is set; None: torch's own default), checked >= 1; yields the number in use and restores
    the previous setting after (verbs run in-process too: tests, the demo)."""
    import torch

    check_at_least("--threads", args.threads, 1)
    threads = args.threads or (None if os.environ.get("OMP_NUM_THREADS") else default)
    before = torch.get_num_threads()
    if threads is not None:
        torch.set_num_threads(threads)
    try:
        yield torch.get_num_threads()
    finally:
        torch.set_num_threads(before)


AMP_MODES = ("auto", "on", "off")


def add_amp(p: argparse.ArgumentParser) -> None:
    """``--amp [auto|on|off]``: autocast the model (:mod:`flashsr.precision`); the default comes from the
    ``FLASHSR_AMP`` environment variable where it is set (checked by :func:`apply_amp`), else ``auto``."""
    p.add_argument("--amp", nargs="?", const="on", default=os.environ.get("FLASHSR_AMP") or "auto", choices=AMP_MODES,
                   help="autocast (bfloat16 on CPU, float16 on CUDA): auto (default; FLASHSR_AMP=auto|on|off sets "
                        "another) measures at load time and uses it only where the hardware does it natively, it "
                        "is faster for this model and it predicts within 1 cm of float32; --amp alone: on")


def apply_amp(upsampler: "Upsampler", args: argparse.Namespace) -> str | None:
    """Set ``upsampler.amp`` from ``--amp``; with ``auto`` returns the measured decision's reason when it timed
    anything (None where reduced precision is emulated, so nothing was measured)."""
    if args.amp not in AMP_MODES:  # a default from FLASHSR_AMP, which argparse does not check
        raise UsageError(f"FLASHSR_AMP={args.amp}: expected one of {', '.join(AMP_MODES)}")
    if args.amp != "auto":
        upsampler.amp = args.amp == "on"
        return None
    from flashsr.precision import choose_amp

    choice = choose_amp(upsampler)
    return choice.reason if choice.measured else None
