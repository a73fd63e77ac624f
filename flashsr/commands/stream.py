"""``flashsr stream``: up-sample a LiDAR live, rotation by rotation, and publish the dense clouds.

``--udp [PORT]`` receives a sensor's packets (Velodyne on 2368, Ouster lidar packets on 7502 by default);
``--pcap FILE`` replays a capture to a loopback port at its recorded timing (``--rate realtime``) or as fast as
it is read (``--rate max``) and receives it the same way. Clouds go to Foxglove (``--foxglove [HOST:]PORT``)
and/or an MCAP file (``--mcap OUT``); see ``docs/streaming.md``.

Stopping: Ctrl-C (SIGINT), SIGTERM (``kill``, ``systemctl stop``) and SIGHUP (the terminal closed) all end the
stream the same way: the frame being up-sampled is dropped, the MCAP file is finished with every frame published and
renamed into place, the summary is printed (:class:`flashsr.errors.stop_signals`). A signal that comes while the
outputs are being finished waits until they are.

Exit codes: 0 the stream ended (a replay's end); 130 stopped by Ctrl-C, 143 by SIGTERM, 129 by SIGHUP (128 + the
signal, as a shell reports it), outputs complete; 2 refused before streaming (bad options, unknown sensor, Ouster
without metadata, unreadable pcap, port in use, output exists, an output that is an input); 1 the stream failed
(what was published is kept). Errors are one line on stderr (:mod:`flashsr.errors`).
"""
from __future__ import annotations

import argparse
import sys
from dataclasses import dataclass
from pathlib import Path
from types import ModuleType
from typing import TYPE_CHECKING

from flashsr.commands._errors import (UsageError, WorkError, add_amp, add_output_policy, add_threads, apply_amp,
                                      apply_output_policy, check_at_least, check_device, check_not_input,
                                      check_out_file, first_line, load_upsampler, model_threads)
from flashsr.errors import interrupted_exit_code, stop_signals

if TYPE_CHECKING:
    from flashsr.infer import Upsampler
    from flashsr.live import Decoder, LiveStats
    from flashsr.live.publish import Publisher
    from flashsr.live.udp import UdpReceiver
    from flashsr.sensors import Sensor

VELODYNE_PORT, OUSTER_PORT = 2368, 7502
#: The model's threads by default: one. On 2 cores, torch's default of one per core competes with the receive
#: and decode threads (benchmarks/README.md, "Live streaming").
STREAM_THREADS = 1


def add_arguments(p: argparse.ArgumentParser) -> None:
    source = p.add_mutually_exclusive_group(required=True)
    source.add_argument("--udp", type=int, nargs="?", const=0, metavar="PORT",
                        help=f"receive packets on this UDP port, every interface (default {VELODYNE_PORT} "
                             f"Velodyne, {OUSTER_PORT} Ouster)")
    source.add_argument("--pcap", metavar="FILE", help="replay a capture through a loopback UDP port")
    p.add_argument("--host", default="0.0.0.0", help="--udp: the address to receive on (default: every interface)")
    p.add_argument("--loop", type=int, default=1, metavar="N",
                   help="--pcap: replay the capture N times, back to back (0: until stopped)")
    p.add_argument("--sensor", default=None,
                   help="Velodyne model (vlp16, hdl32e, vlp32c, ...; default: from the packets) or 'ouster' "
                        "(any os* name; the layout comes from --metadata)")
    p.add_argument("--metadata", default=None, metavar="JSON",
                   help="Ouster metadata file (needed for Ouster; with --pcap found beside the capture)")
    p.add_argument("--model", default=None,
                   help="checkpoint or model name (default: the shipped model trained for the sensor, when the "
                        "sensor is known before the stream starts (--sensor, --metadata, --pcap), else bilinear_skip)")
    p.add_argument("--rate", choices=["realtime", "max"], default="realtime", help="--pcap replay speed")
    p.add_argument("--drop-beams", type=int, default=None, metavar="K",
                   help="the sensor is full-resolution: keep its rows 0::K and up-sample them back onto its own "
                        "layout (e.g. an OS1-64 with its shipped model tulip_tiny_os1-64, trained at 1/4)")
    p.add_argument("--policy", choices=["drop-oldest", "block"], default="drop-oldest",
                   help="when up-sampling is slower than the sensor: keep the newest rotation, or queue all")
    p.add_argument("--mcap", default=None, metavar="OUT", help="write the clouds to this MCAP file")
    p.add_argument("--foxglove", nargs="?", const="8765", default=None, metavar="[HOST:]PORT",
                   help="serve the clouds to Foxglove over WebSocket (default 127.0.0.1:8765)")
    p.add_argument("--sparse", action="store_true", help="also publish the input cloud (/flashsr/points_sparse)")
    p.add_argument("--frame-id", default=None,
                   help="frame_id of the clouds (default: the drivers' frames, 'velodyne' for a Velodyne, "
                        "'os_sensor' for an Ouster: the points are in the sensor frame)")
    p.add_argument("--device", default="cpu", help="cpu, cuda, cuda:N")
    p.add_argument("--compile", action="store_true",
                   help="torch.compile the model before the first packet (tens of seconds on a small CPU), then "
                        "each rotation runs faster (benchmarks/README.md)")
    p.add_argument("--overwrite", action="store_true", help="replace an existing --mcap file")
    add_output_policy(p)
    add_amp(p)
    add_threads(p, f"{STREAM_THREADS}, measured to keep up with a 10 Hz sensor on 2 cores while the packets are "
                   "decoded (benchmarks/README.md)")
    p.add_argument("-v", "--verbose", action="store_true", help="one line per published frame on stderr")


def _endpoint(spec: str) -> tuple[str, int]:
    """``[HOST:]PORT`` -> ``(host, port)``, host 127.0.0.1 by default."""
    host, _, port = spec.rpartition(":")
    if not port.isdigit() or int(port) > 65535:
        raise UsageError(f"--foxglove {spec}: expected [HOST:]PORT, e.g. 8765 or 0.0.0.0:8765")
    return host or "127.0.0.1", int(port)


def _family(args: argparse.Namespace) -> tuple[str, str | None]:
    """``("velodyne", model or None)`` or ``("ouster", None)`` from ``--sensor``, ``--metadata`` and the capture."""
    from flashsr.sources import velodyne

    name = args.sensor.lower() if args.sensor else None
    if name is not None and (name == "ouster" or name.startswith("os")):
        return "ouster", None
    if name is not None:
        try:
            return "velodyne", velodyne.resolve_model(name).name
        except ValueError:
            raise UsageError(f"--sensor {args.sensor}: unknown sensor; give a Velodyne model "
                             f"({', '.join(velodyne.MODELS)}) or 'ouster'") from None
    if args.metadata is not None:
        return "ouster", None
    if args.pcap is not None and not velodyne.looks_like_velodyne(args.pcap):
        return "ouster", None
    return "velodyne", None


def _metadata(args: argparse.Namespace) -> str:
    """The Ouster metadata JSON text (``--metadata``, else found beside ``--pcap``)."""
    from flashsr.sources import find_metadata

    path = args.metadata or (find_metadata(args.pcap) if args.pcap else None)
    if path is None:
        where = f"none found beside {args.pcap}; " if args.pcap else ""
        raise UsageError(f"an Ouster stream needs its metadata: {where}pass --metadata JSON (the sensor's metadata "
                         f"file, e.g. from ouster-cli or http://SENSOR/api/v1/sensor/metadata)")
    from flashsr.sources.ouster import sensor_info

    try:
        text = Path(path).read_text()
        sensor_info(text)
    except OSError as e:
        raise UsageError(f"--metadata {path}: cannot read ({e.strerror or first_line(e)})") from None
    except ValueError as e:
        raise UsageError(f"--metadata {path}: {first_line(e)}") from None
    return text


def _check_mcap(args: argparse.Namespace) -> None:
    if args.mcap is None:
        return
    out = Path(args.mcap)
    metadata = args.metadata
    if metadata is None and args.pcap is not None:
        from flashsr.sources import find_metadata

        metadata = find_metadata(args.pcap)
    check_not_input("--mcap", out, {"--pcap": args.pcap, "--metadata": metadata})
    check_out_file("--mcap", out, args.overwrite)
    if not out.parent.is_dir():  # the MCAP writer makes no folders
        raise UsageError(f"--mcap {out}: folder {out.parent} does not exist")


def run(args: argparse.Namespace) -> int:
    with stop_signals() as stop, model_threads(args, STREAM_THREADS) as threads:  # SIGTERM, SIGHUP: as Ctrl-C
        return _run(args, stop, threads)


@dataclass
class _Stream:
    """A stream set up by :func:`_run`, ready to start: the sensor family (``"velodyne"`` or ``"ouster"``), its
    decoder, the model's name and up-sampler, the bound receiver, the open publisher (serving Foxglove at
    ``foxglove_at``, when given), for a replay the capture's lidar port, and the stream's sensor where it is known
    before the first packet."""

    family: str
    decode: Decoder
    name: str
    upsampler: Upsampler
    receiver: UdpReceiver
    publisher: Publisher
    foxglove_at: tuple[str, int] | None
    pcap_port: int | None
    known: Sensor | None


def _run(args: argparse.Namespace, stop: stop_signals, threads: int) -> int:
    """Check the options, set the stream up (refusals are :class:`UsageError`, before streaming), stream it,
    print its summary; the exit code (0, or 128 + the stopping signal)."""
    foxglove_at = _check_options(args)
    live = _live()
    port = _pcap_port(args.pcap) if args.pcap is not None else None
    family, model = _family(args)
    decode = live.ouster_decoder(_metadata(args)) if family == "ouster" else live.velodyne_decoder(model)
    known = _known_sensor(args, family, model)
    name, upsampler = _load_model(args, known)
    stream = _Stream(family, decode, name, upsampler, *_open(args, family, foxglove_at), foxglove_at, port, known)
    print(_banner(args, stream, threads), file=sys.stderr)
    stats = _stream(args, stream, stop)
    print(f"stream: {stats.summary()}" + (f"; wrote {args.mcap}" if args.mcap else ""))
    return interrupted_exit_code(stats.interrupt) if stats.interrupted else 0


def _check_options(args: argparse.Namespace) -> tuple[str, int] | None:
    """Refuse (:class:`UsageError`) options that do not go together or are out of range, an ``--mcap`` that must
    not be written and an unavailable ``--device``; the Foxglove ``(host, port)``, None without ``--foxglove``."""
    if args.mcap is None and args.foxglove is None:
        raise UsageError("nowhere to publish: give --foxglove [HOST:]PORT and/or --mcap OUT")
    if args.pcap is None and (args.rate != "realtime" or args.loop != 1):
        raise UsageError(f"{'--rate' if args.rate != 'realtime' else '--loop'} applies to --pcap replays only")
    if args.pcap is not None and args.host != "0.0.0.0":
        raise UsageError("--host applies to --udp only (a --pcap replay is received on 127.0.0.1)")
    check_at_least("--loop", args.loop, 0)
    _check_mcap(args)
    if args.udp is not None and not 0 <= args.udp <= 65535:
        raise UsageError(f"--udp {args.udp}: a UDP port is 0-65535 (0: any free port)")
    check_device(args.device)
    return _endpoint(args.foxglove) if args.foxglove is not None else None


def _live() -> ModuleType:
    """:mod:`flashsr.live`, its receiver and publisher importable; :class:`UsageError` naming the extra to install
    when their dependencies are missing."""
    try:
        from flashsr import live
        from flashsr.live import publish, udp  # noqa: F401 - the modules that need the extra's packages
    except ImportError as e:
        raise UsageError(f"flashsr stream needs the sensors extra: pip install 'flashsr[sensors]' ({e})") from None
    return live


def _pcap_port(pcap: str) -> int:
    """The UDP port of the lidar packets in the capture ``pcap``; :class:`UsageError` for one that cannot be
    read."""
    from flashsr.live.udp import lidar_port
    from flashsr.sources import check_pcap

    try:
        check_pcap(pcap)
        return lidar_port(pcap)
    except ValueError as e:
        raise UsageError(f"--pcap {first_line(e)}") from None


def _known_sensor(args: argparse.Namespace, family: str, model: str | None) -> Sensor | None:
    """The stream's sensor where it is known before the first packet: a capture's (its packets' model or
    ``--sensor``, and the metadata, checked here), an Ouster's metadata, a Velodyne ``model`` that names one;
    else None."""
    if args.pcap is not None:
        from flashsr.sources import open_capture

        try:
            return open_capture(args.pcap, sensor=model, metadata=args.metadata).sensor
        except ValueError as e:
            raise UsageError(f"--pcap {first_line(e)}") from None
    if family == "ouster":
        from flashsr.sources.ouster import sensor_from_ouster_metadata

        return sensor_from_ouster_metadata(_metadata(args))
    if model is not None:
        from flashsr.sensors import get_sensor
        from flashsr.sources.velodyne import MODELS

        return get_sensor(MODELS[model].sensor) if MODELS[model].sensor else None
    return None


def _load_model(args: argparse.Namespace, known: Sensor | None) -> tuple[str, Upsampler]:
    """The model's name and its up-sampler on ``--device``, with the output and precision options applied and
    compiled with ``--compile``: ``--model``, else the shipped model for the ``known`` sensor, else bilinear_skip.
    :class:`UsageError` for a ``--drop-beams`` that is not the model's factor and a model trained for another
    sensor than the ``known`` one."""
    from flashsr.infer import SensorMismatch, model_for, target_sensor

    name = args.model or (model_for(known, drop_beams=args.drop_beams) if known else "bilinear_skip")
    upsampler = load_upsampler(name, device=args.device)
    if args.drop_beams is not None and args.drop_beams != upsampler.factor:
        raise UsageError(f"--drop-beams {args.drop_beams}: {name} up-samples by {upsampler.factor}; give "
                         f"--drop-beams {upsampler.factor}")
    if known is not None:
        try:
            target_sensor(upsampler, known, args.drop_beams, name)
        except SensorMismatch as e:
            raise UsageError(first_line(e)) from None
    apply_output_policy(upsampler, args)
    apply_amp(upsampler, args)
    if args.compile:
        upsampler.compile()  # compiles in live.run's warm-up, before the receiver starts
    return name, upsampler


def _open(args: argparse.Namespace, family: str, foxglove_at: tuple[str, int] | None
          ) -> tuple[UdpReceiver, Publisher]:
    """The bound receiver (a replay's on a free loopback port, else ``--udp`` or the family's port on ``--host``)
    and the open publisher; :class:`UsageError`, nothing left open, where either cannot be opened."""
    from flashsr.live.publish import Publisher
    from flashsr.live.udp import UdpReceiver

    default_port = OUSTER_PORT if family == "ouster" else VELODYNE_PORT
    try:
        if args.pcap is not None:
            receiver = UdpReceiver(0, "127.0.0.1", end_on_empty=True)
        else:
            receiver = UdpReceiver(args.udp or default_port, args.host)
    except ValueError as e:
        raise UsageError(first_line(e)) from None
    try:
        return receiver, Publisher(mcap=args.mcap, foxglove_at=foxglove_at, sparse=args.sparse)
    except ValueError as e:
        receiver.close()
        raise UsageError(first_line(e)) from None


def _banner(args: argparse.Namespace, stream: _Stream, threads: int) -> str:
    """The line announcing the stream: its source, model (threads, precision) and outputs."""
    upsampler, foxglove_at = stream.upsampler, stream.foxglove_at
    precision = ("bf16" if upsampler.device.type == "cpu" else "fp16") if upsampler.amp else "float32"
    loops = "" if args.loop == 1 else f", {args.loop or 'endless'} loops"
    source = (f"replaying {args.pcap} ({args.rate}{loops}) via UDP 127.0.0.1:{stream.receiver.port}" if args.pcap
              else f"receiving {stream.family} packets on UDP {args.host}:{stream.receiver.port}")
    sinks = ([f"Foxglove ws://{foxglove_at[0]}:{stream.publisher.port}"] if foxglove_at else []) + (
        [f"MCAP {args.mcap}"] if args.mcap else [])
    return (f"stream: {source}; model {stream.name} ({threads} thread{'s' * (threads > 1)}, {precision}); "
            f"publishing to {', '.join(sinks)}; Ctrl-C (or SIGTERM) to stop")


def _stream(args: argparse.Namespace, stream: _Stream, stop: stop_signals) -> LiveStats:
    """Stream until the replay ends or a stop signal (:func:`flashsr.live.run`), then close the publisher (a
    signal then waits until the MCAP file is finished and in place) and the receiver. :class:`WorkError` for a
    stream or an MCAP file that failed (what was published is kept); :class:`UsageError` for packets that the
    Ouster metadata does not describe (nothing published, no MCAP left)."""
    from flashsr import live
    from flashsr.live.publish import PublishError
    from flashsr.live.udp import loop_pcap
    from flashsr.sources.ouster import MetadataMismatch

    on_frame = (lambda frame: print(frame.line(), file=sys.stderr)) if args.verbose else None
    try:
        return live.run(stream.receiver, stream.decode, stream.upsampler, stream.publisher, policy=args.policy,
                        frame_id=args.frame_id, drop_beams=args.drop_beams, sensor=stream.known,
                        replay_packets=loop_pcap(args.pcap, stream.pcap_port, args.loop) if args.pcap else None,
                        realtime=args.rate == "realtime", on_frame=on_frame)
    except MetadataMismatch as e:  # the packets are another sensor's: a mistake, and nothing was published
        stream.publisher.close(keep=False)
        raise UsageError(f"--metadata {args.metadata or 'beside the capture'}: {first_line(e)}") from None
    except Exception as e:  # noqa: BLE001 - a failed stream is one line; what was published is kept
        raise WorkError(f"stream failed: {first_line(e)}") from e
    finally:
        with stop.held():  # a signal now waits until the MCAP file is finished and in place
            try:
                stream.publisher.close()
            except PublishError as e:  # a file-system failure at the end: the MCAP file could not be finished
                raise WorkError(f"stream failed: {first_line(e)}") from e
            finally:
                stream.receiver.close()
