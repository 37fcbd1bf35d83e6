"""`topmos reproduce` command line: the plan (--dry-run) and its one-line errors (running it is
tested in tests/reproduce)."""

from __future__ import annotations

import json

from typer.testing import CliRunner

from topmos.cli import app

runner = CliRunner()


def test_dry_run_prints_the_plan_and_writes_nothing(tmp_path) -> None:
    out = tmp_path / "run"
    res = runner.invoke(
        app, ["reproduce", "all", "--scale", "cpu", "--out", str(out), "--jobs", "2", "--dry-run"]
    )
    assert res.exit_code == 0, res.output
    assert "stages for table1, table2, table3, table4, iou, cdf, qualitative, probe" in res.output
    for kind in ("simulate", "preprocess", "pretrain", "finetune", "evaluate", "report"):
        assert kind in res.output
    assert "at 2 parallel stage(s) about" in res.output
    assert not out.exists()
    t1 = runner.invoke(
        app,
        [
            "reproduce",
            "table1",
            "--scale",
            "cpu",
            "--out",
            str(out),
            "--dry-run",
            "--num-seeds",
            "5",
        ],
    )
    assert t1.exit_code == 0 and "table1 at scale cpu" in t1.output


def test_paper_scale_dry_run_with_step_times(tmp_path) -> None:
    roots = ["--nuscenes", str(tmp_path), "--kitti", str(tmp_path)]
    res = runner.invoke(
        app,
        [
            "reproduce",
            "table3",
            "--scale",
            "paper",
            "--out",
            str(tmp_path / "p"),
            *roots,
            "--dry-run",
        ],
    )
    assert res.exit_code == 0, res.output
    assert "n/a" in res.output and "GPU" in res.output and "steps" in res.output
    costs = tmp_path / "gpu.json"
    costs.write_text(
        json.dumps(
            {
                "source": "a test table",
                "finetune_step": 0.1,
                "semseg_step": 0.1,
                "probe_step": 0.1,
                "finetune_overhead": 60.0,
                "eval_scan": 0.05,
                "eval_overhead": 30.0,
                "pretrain_step": {"top": 0.5, "also": 0.3, "occ4d": 0.6, "uno": 0.4},
                "pretrain_overhead": 60.0,
                "preprocess_keyframe": 0.2,
                "read_scan": 0.01,
                "simulate_scan": 0.0,
                "report": 30.0,
                "reference_rays": 34720,
                "reference_batch": 4,
            }
        )
    )
    res = runner.invoke(
        app,
        [
            "reproduce",
            "table3",
            "--scale",
            "paper",
            "--out",
            str(tmp_path / "p"),
            *roots,
            "--dry-run",
            "--step-times",
            str(costs),
        ],
    )
    assert res.exit_code == 0, res.output
    assert "a test table" in res.output and "n/a" not in res.output.split("unit costs")[0]


def test_one_line_errors(tmp_path) -> None:
    out = ["--out", str(tmp_path / "r")]
    bad = runner.invoke(app, ["reproduce", "table9", "--scale", "smoke", *out])
    assert bad.exit_code == 1 and "unknown experiment 'table9'" in bad.output
    bad = runner.invoke(app, ["reproduce", "all", "--scale", "huge", *out])
    assert bad.exit_code == 1 and "unknown scale" in bad.output
    bad = runner.invoke(app, ["reproduce", "all", "--scale", "paper", *out, "--dry-run"])
    assert bad.exit_code == 1 and "--nuscenes" in bad.output
    bad = runner.invoke(app, ["reproduce", "all", "--scale", "smoke", *out, "--set", "lr=1"])
    assert bad.exit_code == 1 and "must start with" in bad.output
    bad = runner.invoke(
        app, ["reproduce", "all", "--scale", "smoke", *out, "--world", str(tmp_path / "none.yaml")]
    )
    assert bad.exit_code == 1 and "not found" in bad.output
    world = tmp_path / "w.yaml"
    world.write_text("moving_vehicles_per_100m: -3\n")
    bad = runner.invoke(
        app, ["reproduce", "all", "--scale", "smoke", *out, "--world", str(world), "--dry-run"]
    )
    assert bad.exit_code == 1 and "moving_vehicles_per_100m" in bad.output
    bad = runner.invoke(app, ["reproduce", "all", "--scale", "smoke", *out, "--launcher", "pbs"])
    assert bad.exit_code == 1 and "unknown launcher" in bad.output
    empty = runner.invoke(app, ["reproduce", "all", "--scale", "smoke", *out, "--report-only"])
    assert empty.exit_code == 1 and "no stage of this plan has finished yet" in empty.output
    assert not (tmp_path / "r" / "report.md").exists()
