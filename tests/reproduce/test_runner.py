"""The runner on real (cheap) stages: local worker processes, submitit's local executor, failures,
locks, and the SLURM submission's dependencies (with a stand-in executor)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest

from topmos.pipelines.simulate import SimulateConfig
from topmos.reproduce.dag import DONE, LOG, Plan, Stage, StageBusy, is_done, stage_lock
from topmos.reproduce.runner import execute_stage, prepare, run_plan


def tiny_plan(out: Path, split: str = "val", extra: Stage | None = None) -> Plan:
    """A KITTI-layout world of 9 one-scan sequences (08 is "val") and the CDF of a split."""
    sim = SimulateConfig(preset="kitti-small", sequences=9, scans=1, seed=5, format="kitti")
    plan = Plan(out)
    plan.add(Stage("data", "simulate", {"simulate": sim.model_dump(mode="json")}, cost=2.0))
    plan.add(Stage("cdf", "cdf", {"split": split}, {"data": "data"}, cost=1.0))
    if extra is not None:
        plan.add(extra)
    return plan


def test_local_runner_runs_skips_and_reruns_only_the_changed_stage(tmp_path: Path) -> None:
    lines: list[str] = []
    plan = tiny_plan(tmp_path)
    s = run_plan(plan, jobs=1, echo=lines.append, poll_s=0.1)
    assert s.ok and s.ran == ["data", "cdf"] and not s.skipped
    done = json.loads((plan.folder("cdf") / DONE).read_text())
    assert done["info"]["scans"] == 1 and done["cpu_s"] > 0 and done["wall_s"] > 0
    assert "=== cdf" in (plan.folder("cdf") / LOG).read_text()  # the stage's output went there
    assert any("done  cdf" in x and "2/2 done" in x for x in lines)
    progress = json.loads((tmp_path / "progress.json").read_text())
    assert progress["done"] == 2 and progress["waiting"] == 0
    # again: nothing to do
    s = run_plan(tiny_plan(tmp_path), jobs=1, echo=None)
    assert s.ran == [] and s.skipped == ["data", "cdf"]
    # another split for the CDF: only that stage runs, in a new folder; the old one stays
    plan2 = tiny_plan(tmp_path, split="train")
    s = run_plan(plan2, jobs=2, echo=None, poll_s=0.1)
    assert s.ran == ["cdf"] and s.skipped == ["data"]
    assert plan2.folder("cdf") != plan.folder("cdf") and is_done(
        plan.folder("cdf"), plan.key("cdf")
    )
    assert json.loads((plan2.folder("cdf") / DONE).read_text())["info"]["scans"] == 8
    # --redo runs a kind again in place
    s = run_plan(plan2, echo=None, redo_kinds={"cdf"}, poll_s=0.1)
    assert s.ran == ["cdf"]


def test_a_failed_stage_blocks_its_dependants_and_keeps_its_traceback(tmp_path: Path) -> None:
    after = Stage("after", "cdf", {"split": "val"}, {"data": "cdf"})
    plan = tiny_plan(tmp_path, split="no-such-split", extra=after)
    lines: list[str] = []
    s = run_plan(plan, jobs=1, echo=lines.append, poll_s=0.1)
    assert not s.ok
    assert list(s.failed) == ["cdf"] and "no-such-split" in s.failed["cdf"]
    assert s.blocked == ["after"] and s.ran == ["data"]
    assert "no-such-split" in (plan.folder("cdf") / "error.txt").read_text()
    assert not (plan.folder("cdf") / DONE).exists()
    assert any("FAILED cdf" in x for x in lines)


def test_a_stage_another_process_runs_is_not_run_twice(tmp_path: Path) -> None:
    plan = tiny_plan(tmp_path)
    prepare(plan)
    with stage_lock(plan.folder("data")), pytest.raises(StageBusy):
        execute_stage(plan.folder("data"), redirect=False)
    rec = execute_stage(plan.folder("data"), redirect=False)
    assert rec["key"] == plan.key("data")
    # a finished stage is not run again, even when asked directly
    assert execute_stage(plan.folder("data"), redirect=False)["finished"] == rec["finished"]


def test_submitit_local_executor(tmp_path: Path) -> None:
    pytest.importorskip("submitit")
    plan = tiny_plan(tmp_path)
    s = run_plan(plan, jobs=2, launcher="submitit-local", echo=None, poll_s=0.2)
    assert s.ok and sorted(s.ran) == ["cdf", "data"]
    assert is_done(plan.folder("cdf"), plan.key("cdf"))
    job = json.loads((plan.folder("cdf") / "job.json").read_text())
    assert job["cluster"] == "local"
    assert any((tmp_path / "submitit").rglob("*_result.pkl"))
    assert run_plan(tiny_plan(tmp_path), launcher="submitit-local", echo=None).ran == []


class _FakeJob:
    def __init__(self, fn: Any, args: tuple, job_id: int) -> None:
        self.fn, self.args, self.job_id = fn, args, job_id
        self._result: Any = None
        self._ran = False

    def done(self) -> bool:
        if not self._ran:
            self._result = self.fn(*self.args[:3], redirect=False)
            self._ran = True
        return True

    def result(self) -> Any:
        return self._result

    def cancel(self, check: bool = True) -> None:
        pass


class _FakeExecutor:
    """Records the parameters of each submission; runs jobs when polled (in submission order)."""

    submitted: list[dict[str, Any]] = []

    def __init__(self, folder: Any, cluster: str | None = None) -> None:
        assert cluster == "slurm"
        self.params: dict[str, Any] = {}

    def update_parameters(self, **kw: Any) -> None:
        self.params = dict(kw)

    def submit(self, fn: Any, *args: Any) -> _FakeJob:
        job = _FakeJob(fn, args, 100 + len(self.submitted))
        self.submitted.append({"params": self.params, "job_id": job.job_id, "folder": args[0]})
        return job


def test_slurm_submission_sets_afterok_dependencies(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    submitit = pytest.importorskip("submitit")
    monkeypatch.setattr(submitit, "AutoExecutor", _FakeExecutor)
    _FakeExecutor.submitted = []
    from topmos.reproduce.runner import SlurmOptions

    plan = tiny_plan(tmp_path)
    s = run_plan(
        plan,
        launcher="slurm",
        slurm=SlurmOptions(partition="gpu", gpus=2, time_min=30),
        echo=None,
        poll_s=0.0,
    )
    assert s.ok
    data, cdf = _FakeExecutor.submitted
    assert "dependency" not in data["params"]["slurm_additional_parameters"]
    assert cdf["params"]["slurm_additional_parameters"]["dependency"] == f"afterok:{data['job_id']}"
    assert cdf["params"]["slurm_partition"] == "gpu" and cdf["params"]["timeout_min"] == 30
    assert "gpus_per_node" not in cdf["params"]  # the CDF stage uses no device


def test_partial_cells_keep_only_seeds_finished_for_every_init() -> None:
    from topmos.reproduce.runner import partial_cells

    def cell(init: str, fraction: float, seed: int) -> dict[str, Any]:
        tail = f"{init}/{fraction}/{seed}"
        return {
            "init": init,
            "fraction": fraction,
            "seed": seed,
            "evaluate": f"evaluate/{tail}",
            "finetune": f"finetune/{tail}",
        }

    cells = {
        "table1": [cell(i, f, s) for f in (0.05, 0.5) for s in (0, 1) for i in ("scratch", "top")],
        "table3": [cell(i, 0.1, 0) for i in ("scratch", "top")],
    }
    done = {
        f"{k}/{i}/0.05/{s}"
        for k in ("evaluate", "finetune")
        for i in ("scratch", "top")
        for s in (0, 1)
    }
    done |= {"evaluate/scratch/0.5/0", "finetune/scratch/0.5/0", "finetune/top/0.5/0"}
    done |= {"finetune/scratch/0.1/0", "evaluate/scratch/0.1/0", "evaluate/top/0.1/0"}
    kept, n_kept, n_all = partial_cells(cells, done)
    # 5 %: both seeds complete; 50 %: seed 0 lacks TOP's evaluation; table 3: TOP's fine-tuning
    # record is missing (an evaluation is never counted without its run)
    assert {(c["fraction"], c["seed"], c["init"]) for c in kept["table1"]} == {
        (0.05, s, i) for s in (0, 1) for i in ("scratch", "top")
    }
    assert "table3" not in kept
    assert (n_kept, n_all) == (4, 10)
