"""``flashsr study``: variants x seeds trained, finished runs reused, one evaluation, mean and std over seeds."""
import json
import math
import statistics
from pathlib import Path

import pytest
import yaml

from flashsr.cli import main
from flashsr.study import read_study
from flashsr.models.factory import read_meta
from flashsr.train.config import load_config

from conftest import tiny_config


@pytest.fixture
def study_file(tiny_root, tmp_path):
    base = tiny_config(tiny_root, tmp_path / "unused", epochs=2)
    (tmp_path / "base.yaml").write_text(yaml.safe_dump(base))
    study = {"base": "base.yaml", "variants": {"small": {}, "smaller": {"model.kwargs.base": 4}},
             "seeds": [0, 1], "compare": ["bicubic"], "data": str(tiny_root / "drive3"), "protocol": "valid"}
    path = tmp_path / "study.yaml"
    path.write_text(yaml.safe_dump(study))
    return path


@pytest.mark.slow
def test_study_trains_evaluates_and_reuses_runs(study_file, tmp_path, capsys):
    out = tmp_path / "out"
    assert main(["study", str(study_file), "--out", str(out)]) == 0
    assert sorted(p.name for p in out.iterdir() if p.is_dir()) == ["small_s0", "small_s1", "smaller_s0", "smaller_s1"]
    assert yaml.safe_load((out / "smaller_s1" / "config.yaml").read_text())["model"]["kwargs"] == {"base": 4}
    result = json.loads((out / "study.json").read_text())
    runs, summary = result["runs"], result["summary"]
    assert result["frames"] == 4 and set(summary) == {"small", "smaller", "bicubic"}
    for variant in ("small", "smaller"):
        maes = [runs[variant][s]["mae"] for s in ("0", "1")]
        assert maes[0] != maes[1]  # another seed, another run
        assert summary[variant]["mae"] == pytest.approx(statistics.fmean(maes))
        assert summary[variant]["mae_std"] == pytest.approx(statistics.stdev(maes))
        vals = [runs[variant][s]["val_mae"] for s in ("0", "1")]  # each run's validation after its last epoch
        assert vals == [read_meta(out / f"{variant}_s{s}" / "last.safetensors")["val_mae"] for s in (0, 1)]
        assert summary[variant]["val_mae"] == pytest.approx(statistics.fmean(vals))
    assert summary["bicubic"]["seeds"] == 1 and math.isnan(summary["bicubic"]["mae_std"])
    assert "val_mae" not in summary["bicubic"]  # not trained
    md = (out / "study.md").read_text()
    assert "| `smaller` | 2 |" in md and "final val MAE" in md and md.splitlines()[-1].endswith("| - |")
    # a second call reuses the finished runs (the weights stay as they are) and reports the same numbers
    before = (out / "small_s0" / "best.safetensors").stat().st_mtime_ns
    capsys.readouterr()
    assert main(["study", str(study_file), "--out", str(out)]) == 0
    assert (out / "small_s0" / "best.safetensors").stat().st_mtime_ns == before
    assert json.loads((out / "study.json").read_text())["summary"] == summary


def test_study_file_errors(study_file, tmp_path):
    good = yaml.safe_load(study_file.read_text())
    for change, message in [({"variants": {}}, "non-empty 'variants'"), ({"seeds": [0.5]}, "seeds must be"),
                            ({"simulate": {"frames": 2}}, "exactly one of 'data'"),
                            ({"base": "nope.yaml"}, "not found"),
                            ({"protocol": "x"}, "protocol"), ({"colour": 1}, "unknown key"),
                            ({"compare": ["small"]}, "both a variant and a baseline")]:
        bad = tmp_path / "bad.yaml"
        bad.write_text(yaml.safe_dump({**good, **change}))
        with pytest.raises(ValueError, match=message):
            read_study(bad)
    study = read_study(study_file, ["train.epochs=1"])
    assert study.run_overrides("smaller", 1, tmp_path) == [
        "train.epochs=1", "model.kwargs.base=4", "train.seed=1", f"train.out_dir={tmp_path / 'smaller_s1'}"]
    assert main(["study", str(tmp_path / "missing.yaml"), "--out", str(tmp_path / "o")]) == 2


@pytest.mark.parametrize("path", sorted((Path(__file__).resolve().parents[2] / "configs").glob("study_*.yaml")),
                         ids=lambda p: p.stem)
def test_shipped_study_files_parse(path):
    study = read_study(path)
    assert study.base.is_file() and study.variants and study.seeds
    for variant in study.variants:  # every run's config loads
        load_config(study.base, study.run_overrides(variant, study.seeds[-1], Path("runs/x")))
