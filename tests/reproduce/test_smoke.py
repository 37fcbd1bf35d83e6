"""`topmos reproduce all --scale smoke` end to end, once per session through the command line:
killed with -9 in the middle, run again to the end (no finished stage redone), then once more
(every stage done, quick). The tests below read what that left behind. Marked slow (a few
minutes on 2 cores)."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch

from topmos.reproduce.dag import DONE
from topmos.reproduce.scales import EXTRA_INITS, INITS
from topmos.reproduce.stats import ScanRecords

pytestmark = pytest.mark.slow

CLI = [sys.executable, "-c", "from topmos.cli import main; main()"]
#: stages finished before the first run is killed
KILL_AFTER = 24


def _done(out: Path) -> dict[Path, bytes]:
    return {p: p.read_bytes() for p in (out / "stages").glob("*/*/" + DONE)}


def _command(out: Path) -> list[str]:
    return [*CLI, "reproduce", "all", "--scale", "smoke", "--out", str(out), "--jobs", "2"]


@pytest.fixture(scope="module")
def smoke(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    out = tmp_path_factory.mktemp("reproduce-smoke") / "run"
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    # 1. start, and kill the whole process group with SIGKILL once some stages are done
    t0 = time.perf_counter()
    log = open(out.parent / "first.log", "w")
    proc = subprocess.Popen(
        _command(out), stdout=log, stderr=subprocess.STDOUT, env=env, start_new_session=True
    )
    deadline = time.time() + 900
    while proc.poll() is None and len(_done(out)) < KILL_AFTER and time.time() < deadline:
        time.sleep(0.5)
    assert proc.poll() is None, f"the first run ended before it could be killed: {log.name}"
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
    log.close()
    before = _done(out)
    running = [p for p in (out / "stages").glob("*/*") if not (p / DONE).exists()]
    # the report of what is finished so far, running nothing
    partial = subprocess.run(
        [*_command(out), "--report-only"], capture_output=True, text=True, env=env, timeout=300
    )
    partial_report = (out / "report.md").read_text() if (out / "report.md").is_file() else ""
    partial_results = json.loads((out / "results.json").read_text()) if partial_report else {}
    assert _done(out) == before, "--report-only ran a stage"
    # 2. the rerun finishes
    t1 = time.perf_counter()
    second = subprocess.run(_command(out), capture_output=True, text=True, env=env, timeout=1800)
    t2 = time.perf_counter()
    # 3. and once more: everything is done
    third = subprocess.run(_command(out), capture_output=True, text=True, env=env, timeout=300)
    t3 = time.perf_counter()
    return {
        "out": out,
        "before": before,
        "interrupted": running,
        "partial": partial,
        "partial_report": partial_report,
        "partial_results": partial_results,
        "second": second,
        "third": third,
        "seconds": {"first": t1 - t0, "second": t2 - t1, "third": t3 - t2},
    }


def test_kill_then_rerun_finishes_without_redoing_finished_stages(smoke: dict[str, Any]) -> None:
    second = smoke["second"]
    assert second.returncode == 0, second.stdout[-3000:] + second.stderr[-3000:]
    before = smoke["before"]
    assert len(before) >= 24
    for path, content in before.items():
        assert path.read_bytes() == content, f"{path.parent} was run again"
    assert f"{len(before)} were done before" in second.stdout
    # every stage is done now, the interrupted ones included
    after = _done(smoke["out"])
    assert len(after) == len(json.loads((smoke["out"] / "plan.json").read_text()))
    assert all((p / DONE) in after for p in smoke["interrupted"])


def test_report_only_writes_a_partial_report_of_the_finished_stages(
    smoke: dict[str, Any],
) -> None:
    partial = smoke["partial"]
    assert partial.returncode == 0, partial.stdout[-3000:] + partial.stderr[-3000:]
    assert "(partial: only the finished stages)" in partial.stdout
    assert "**Partial report**" in smoke["partial_report"]
    part = smoke["partial_results"]["partial"]
    assert part["cells_planned"] > part["cells"] and part["stages_left"]
    # only finished stages feed it: their records are listed, the unfinished ones are not
    stages = smoke["partial_results"]["stages"]
    assert "report" not in stages and len(stages) == len(smoke["before"])
    # the full report of the rerun replaced it
    assert "**Partial report**" not in (smoke["out"] / "report.md").read_text()


def test_third_run_finds_every_stage_done_quickly(smoke: dict[str, Any]) -> None:
    third = smoke["third"]
    assert third.returncode == 0, third.stderr[-3000:]
    assert "ran 0 stages" in third.stdout and "every stage is done" in third.stdout
    assert smoke["seconds"]["third"] < 30


def test_report_files_and_figures(smoke: dict[str, Any]) -> None:
    out = smoke["out"]
    report = (out / "report.md").read_text()
    for title in (
        "Table 1",
        "Table 2",
        "Table 3",
        "Table 4",
        "conventional IoU",
        "cumulative distribution",
        "Qualitative",
        "Probe",
        "Pre-training",
        "Wall time, machine, versions",
        "Config hashes",
    ):
        assert title in report
    for name in (
        "table1",
        "table2",
        "table3",
        "table4",
        "probe",
        "cdf",
        "qualitative",
        "stage_times",
        "pretrain_loss",
    ):
        png = out / "figures" / f"{name}.png"
        assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n", name
    results = json.loads((out / "results.json").read_text())
    assert {"table1", "table2", "table3", "table4", "iou", "probe", "cdf"} <= set(
        results["statistics"]
    )
    assert results["machine"]["cores"] and results["versions"]["torch"]
    # every per-seed number is in the CSV: 2 seeds x 2 fractions x every init of table 1
    import csv

    rows = list(csv.DictReader(open(out / "results.csv")))
    t1 = {(r["init"], r["fraction"], r["seed"]) for r in rows if r["experiment"] == "table1"}
    assert len(t1) == (len(INITS) + len(EXTRA_INITS["table1"])) * 2 * 2  # inits x fractions x seeds
    stats = results["statistics"]["table1"]["0.05"]["top"]
    assert stats["vs_scratch"]["iou_wo/iou_wo"]["n"] == 2
    assert len(stats["recall_obj/recall_obj"]["values"]) == 2


def test_paired_design_same_subset_for_every_init(smoke: dict[str, Any]) -> None:
    out = smoke["out"]
    plan = json.loads((out / "plan.json").read_text())

    def fewshot(name: str) -> dict[str, Any]:
        return json.loads((out / plan[name]["folder"] / DONE).read_text())["info"]["fewshot"]

    for seed in (0, 1):
        splits = {
            init: fewshot(f"finetune/nus/mos/{init}/f50/s{seed}")
            for init in ("scratch", "top", "also", "occ4d", "uno")
        }
        trains = {tuple(s["train"]) for s in splits.values()}
        vals = {tuple(s["val"]) for s in splits.values()}
        assert len(trains) == 1 and len(vals) == 1
    assert fewshot("finetune/nus/mos/top/f50/s0")["train"] != []


def test_per_scan_records_add_up_to_the_evaluation(smoke: dict[str, Any]) -> None:
    out = smoke["out"]
    plan = json.loads((out / "plan.json").read_text())
    folder = out / plan["evaluate/nus/mos/top/f50/s0"]["folder"]
    done = json.loads((folder / DONE).read_text())
    for selection in ("recall_obj", "iou_wo"):
        metrics = json.loads((folder / done["outputs"][selection]["metrics"]).read_text())[
            "metrics"
        ]
        with np.load(folder / done["outputs"][selection]["scans"]) as z:
            rec = ScanRecords.load(z)
        m = rec.metrics()
        for key in ("iou_wo", "iou", "recall_obj"):
            want = metrics[key]
            assert (want is None and np.isnan(m[key])) or m[key] == pytest.approx(want)
        assert rec.num_scans == metrics["num_scans"]


def plan_key(out: Path, name: str) -> str:
    return json.loads((out / "plan.json").read_text())[name]["folder"]


def test_probe_encoder_equals_the_export(smoke: dict[str, Any]) -> None:
    out = smoke["out"]
    probe = out / plan_key(out, "finetune/nus/probe/top/f50/s0")
    done = json.loads((probe / DONE).read_text())
    ckpt = torch.load(
        probe / done["outputs"]["best_iou_wo"], map_location="cpu", weights_only=False
    )
    export = torch.load(
        out / plan_key(out, "export/nus/top") / "encoder.pt", map_location="cpu", weights_only=True
    )
    enc = {
        k[len("net.encoder.") :]: v
        for k, v in ckpt["state_dict"].items()
        if k.startswith("net.encoder.")
    }
    assert enc.keys() == export["state_dict"].keys()
    for k, v in export["state_dict"].items():
        assert torch.equal(enc[k], v), k
    head = [k for k in ckpt["state_dict"] if k.startswith("net.head.")]
    assert head  # and the linear head trained (it exists and is not part of the export)
