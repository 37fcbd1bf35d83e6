"""A run that spans sessions: code fingerprints in the keys, the committed store, stale
dependants, a deliberate resume across a code change, and sub-grids."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest

from topmos.pipelines.simulate import SimulateConfig
from topmos.reproduce.code import PACKAGE_ROOT, code_fingerprints, kind_modules
from topmos.reproduce.dag import DONE, PRUNED, Plan, Stage, read_json, write_done
from topmos.reproduce.plan import ReproduceOptions, build_plan, expand
from topmos.reproduce.runner import done_stages, prepare, run_plan, stage_records
from topmos.reproduce.scales import CPU, SMOKE
from topmos.reproduce.stages import STAGE_KINDS
from topmos.reproduce.store import Store, kept_files

# --- code fingerprints -------------------------------------------------------------------------


@pytest.fixture(scope="module")
def source_copy(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A copy of the topmos package to edit."""
    root = tmp_path_factory.mktemp("src") / "topmos"
    shutil.copytree(PACKAGE_ROOT, root, ignore=shutil.ignore_patterns("__pycache__"))
    return root


def _edit(path: Path, text: str = "\n# edited\n") -> None:
    path.write_text(path.read_text() + text)


def test_a_code_change_changes_the_fingerprints_of_exactly_the_kinds_that_reach_it(
    source_copy: Path,
) -> None:
    before = code_fingerprints(source_copy)
    assert before == code_fingerprints(PACKAGE_ROOT)  # the copy is the same source
    fns = {k: f.__name__ for k, f in STAGE_KINDS.items()}
    reach = {k: set(kind_modules(fn, source_copy)) for k, fn in fns.items()}
    # the kinds import what they run: the MOS head is trained, tested and pictured, not simulated
    assert (
        "topmos.models.mos_head" in reach["finetune"]
        and "topmos.pipelines.evaluate" in (reach["evaluate"])
    )
    assert "topmos.models.mos_head" not in reach["simulate"]
    assert "topmos.viz.results" in reach["report"] and "topmos.viz.results" not in reach["pretrain"]
    for module, rel in (
        ("topmos.models.mos_head", "models/mos_head.py"),
        ("topmos.viz.results", "viz/results.py"),
        ("topmos.data.simulator.world", "data/simulator/world.py"),
    ):
        _edit(source_copy / rel)
        after = code_fingerprints(source_copy)
        changed = {k for k in before if before[k] != after[k]}
        assert changed == {k for k in reach if module in reach[k]}, module
        assert changed  # never a change that no key sees
        before = after
    # a stage function of the stages module: that kind only (and no other definition)
    stages = source_copy / "reproduce" / "stages.py"
    text = stages.read_text()
    stages.write_text(
        text.replace('"""Object sizes of the moving objects', '"""Sizes of the moving')
    )
    after = code_fingerprints(source_copy)
    assert {k for k in before if before[k] != after[k]} == {"cdf"}


def test_plan_keys_change_for_the_changed_kinds_and_their_dependants_only(
    tmp_path: Path,
) -> None:
    code = code_fingerprints()
    base, _ = build_plan(ReproduceOptions(expand(["all"]), SMOKE, tmp_path, code=code))
    for kind in ("finetune", "report", "simulate", "pretrain"):
        new_code = {**code, kind: "0" * 16}
        new, _ = build_plan(ReproduceOptions(expand(["all"]), SMOKE, tmp_path, code=new_code))
        diff = {s.name for s in base if base.key(s.name) != new.key(s.name)}
        of_kind = {s.name for s in base if s.kind == kind}
        assert of_kind and diff == of_kind | base.dependants(of_kind), kind
    # the settings keys (the code left out) stay
    assert all(base.settings_key(s.name) == new.settings_key(s.name) for s in base)


# --- the store: a fresh folder resumes from it -------------------------------------------------


def tiny_plan(out: Path, splits: tuple[str, ...] = ("val",)) -> Plan:
    sim = SimulateConfig(preset="kitti-small", sequences=9, scans=1, seed=5, format="kitti")
    plan = Plan(out, code=code_fingerprints())
    plan.add(Stage("data", "simulate", {"simulate": sim.model_dump(mode="json")}, cost=2.0))
    for split in splits:
        plan.add(Stage(f"cdf/{split}", "cdf", {"split": split}, {"data": "data"}, cost=1.0))
    return plan


def test_a_run_resumed_in_a_fresh_folder_from_the_store_skips_every_finished_stage(
    tmp_path: Path,
) -> None:
    store = Store(tmp_path / "store")
    first = tiny_plan(tmp_path / "session1")
    s = run_plan(first, jobs=1, echo=None, poll_s=0.1, store=store)
    assert s.ok and s.ran == ["data", "cdf/val"]
    # the store holds the records and the small results, not the dataset
    data_rec = read_json(store.folder("simulate", first.key("data")) / DONE)
    assert data_rec is not None and data_rec["code"] == first.codes["data"]
    assert not any(store.folder("simulate", first.key("data")).rglob("*.bin"))
    assert (store.folder("cdf", first.key("cdf/val")) / "sizes.npy").is_file()
    # a new machine: an empty folder and the store
    fresh = tiny_plan(tmp_path / "session2")
    s = run_plan(fresh, jobs=1, echo=None, poll_s=0.1, store=store)
    assert s.ran == [] and sorted(s.skipped) == ["cdf/val", "data"]
    assert (fresh.folder("cdf/val") / "sizes.npy").is_file()
    assert "data/" in json.dumps(read_json(fresh.folder("data") / PRUNED))
    # a new stage that reads the data: the data are simulated again (same key, same data), the
    # finished CDF is not stale
    more = tiny_plan(tmp_path / "session2", ("val", "train"))
    s = run_plan(more, jobs=1, echo=None, poll_s=0.1, store=store)
    assert sorted(s.ran) == ["cdf/train", "data"] and s.skipped == ["cdf/val"]


def _finished(plan: Plan, name: str, files: dict[str, str], outputs: dict) -> None:
    """A hand-made finished stage: ``files`` written, its ``done.json`` reading the inputs."""
    folder = plan.folder(name)
    folder.mkdir(parents=True, exist_ok=True)
    for rel, text in files.items():
        (folder / rel).parent.mkdir(parents=True, exist_ok=True)
        (folder / rel).write_text(text)
    spec = plan.spec(name)
    runs = {}
    from topmos.reproduce.dag import identity

    for role, dep in plan.stages[name].deps.items():
        runs[role] = identity(read_json(plan.folder(dep) / DONE) or {})
    write_done(folder, spec, outputs, {}, 1.0, 1.0, 0.0, input_runs=runs)


def chain(out: Path) -> Plan:
    """data -> finetune -> evaluate, and a qualitative panel reading one checkpoint."""
    plan = Plan(out, code={"simulate": "a", "finetune": "b", "evaluate": "c", "qualitative": "d"})
    plan.add(Stage("data", "simulate", {"n": 1}))
    plan.add(Stage("ft", "finetune", {"lr": 1}, {"data": "data"}))
    plan.add(Stage("ev", "evaluate", {"split": "val"}, {"data": "data", "finetune": "ft"}))
    plan.add(Stage("qual", "qualitative", {}, {"data": "data", "m": "ft"}))
    plan.need("qual", "ft", {"best_iou_wo"})
    return plan


def make_chain(out: Path) -> Plan:
    plan = chain(out)
    _finished(plan, "data", {"data/scan.bin": "x" * 100}, {"data": "data"})
    ckpts = {"best_iou_wo": "run/best_iou_wo.ckpt", "last": "run/last.ckpt"}
    _finished(
        plan,
        "ft",
        {"run/best_iou_wo.ckpt": "w" * 50, "run/last.ckpt": "l" * 50, "run/sel.json": "{}"},
        {**ckpts, "selection": "run/sel.json"},
    )
    _finished(plan, "ev", {"m.json": "{}", "scans.npz": "s"}, {"iou_wo": {"metrics": "m.json"}})
    _finished(plan, "qual", {"q.png": "p"}, {"picture": "q.png"})
    return plan


def test_store_keeps_what_later_stages_need_and_a_restored_stage_serves_only_those(
    tmp_path: Path,
) -> None:
    plan = make_chain(tmp_path / "a")
    store = Store(tmp_path / "store")
    for s in plan:
        store.save(plan, s.name)
    ft = read_json(plan.folder("ft") / DONE)
    assert sorted(kept_files(ft, store.extra_outputs(plan, "ft"))) == [
        "run/best_iou_wo.ckpt",  # the qualitative panel reads it
        "run/sel.json",
    ]
    assert kept_files(ft) == ["run/sel.json"]

    def todo(out: Path, remove: tuple[str, ...] = (), redo: set[str] = frozenset()) -> set[str]:
        fresh = chain(out)
        records, absent = stage_records(fresh, store)
        for name in remove:
            records.pop(name)
        return {s.name for s in fresh} - done_stages(fresh, records, absent, redo)

    assert todo(tmp_path / "b") == set()
    # the evaluation must run again: it reads every checkpoint, so the fine-tuning runs again,
    # and the panel that read the old run is stale; the data are regenerated, not the others
    assert todo(tmp_path / "c", ("ev",)) == {"data", "ft", "ev", "qual"}
    # only the panel: its checkpoint is in the store, the fine-tuning stays done
    assert todo(tmp_path / "d", ("qual",)) == {"data", "qual"}
    # --redo finetune: its evaluation and the panel are no longer done (and the fine-tuning
    # reads the data, which a fresh folder has only as a record)
    assert todo(tmp_path / "e", redo={"finetune"}) == {"data", "ft", "ev", "qual"}
    assert todo(tmp_path / "a", redo={"finetune"}) == {"ft", "ev", "qual"}  # data there


def test_a_stage_whose_input_ran_again_is_no_longer_done(tmp_path: Path) -> None:
    plan = make_chain(tmp_path)
    done, todo = prepare(plan)
    assert todo == []
    # the fine-tuning ran again under the same key (a --redo cut short before its evaluation)
    rec = read_json(plan.folder("ft") / DONE)
    _finished(plan, "ft", {}, rec["outputs"])
    assert read_json(plan.folder("ft") / DONE)["run_id"] != rec["run_id"]
    done, todo = prepare(plan)
    assert todo == ["ev", "qual"]
    assert not (plan.folder("ev") / DONE).exists()  # so that a worker does not skip it


def test_accept_code_keeps_finished_runs_of_other_code_and_records_them(tmp_path: Path) -> None:
    store = Store(tmp_path / "store")
    old = make_chain(tmp_path / "a")
    for s in old:
        store.save(old, s.name)
    from topmos.reproduce.store import previous_records

    new_code = {"simulate": "a", "finetune": "B", "evaluate": "c", "qualitative": "d"}

    def rebuilt(accept: tuple[str, ...]) -> Plan:
        found = previous_records(tmp_path / "b", store)
        plan = Plan(tmp_path / "b", new_code, accept, lambda n: found.get(n, []))
        for s in chain(tmp_path / "x"):
            plan.add(s)
        return plan

    strict = rebuilt(())
    assert strict.key("ft") != old.key("ft") and strict.key("ev") != old.key("ev")
    kept = rebuilt(("finetune",))
    assert kept.key("ft") == old.key("ft") and kept.accepted == {"ft": "b"}
    assert kept.key("ev") == old.key("ev")  # its input is the kept run; its own code unchanged
    records, absent = stage_records(kept, store)
    assert done_stages(kept, records, absent) == {s.name for s in kept}


# --- sub-grids ---------------------------------------------------------------------------------


def test_sub_grids_select_exactly_the_named_cells_and_keep_their_keys(tmp_path: Path) -> None:
    full, fp = build_plan(ReproduceOptions(expand(["all"]), CPU, tmp_path))
    sub, sp = build_plan(
        ReproduceOptions(
            expand(["all"]),
            CPU,
            tmp_path,
            inits=("scratch", "top"),
            fractions=(0.05, 0.5),
            seeds=(1,),
        )
    )
    cells = {(e, c["init"], c["fraction"], c["seed"]) for e, cs in sp.cells.items() for c in cs}
    want = {
        (e, c["init"], c["fraction"], c["seed"])
        for e, cs in fp.cells.items()
        for c in cs
        if c["init"] in ("scratch", "top") and c["fraction"] in (0.05, 0.5) and c["seed"] == 1
    }
    assert (
        cells == want and ("table1", "top", 0.5, 1) in cells and ("table2", "top", 0.5, 1) in cells
    )
    # every stage of the sub-grid has its key of the full grid (the report aside)
    assert all(full.key(s.name) == sub.key(s.name) for s in sub if s.name != "report")
    assert "qualitative/nus" not in sub  # its panel needs every init
    assert not any("/also" in s.name for s in sub)
    with pytest.raises(ValueError, match="--inits"):
        build_plan(ReproduceOptions(expand(["table1"]), CPU, tmp_path, inits=("nope",)))
    with pytest.raises(ValueError, match="--fractions"):
        build_plan(ReproduceOptions(expand(["table1"]), CPU, tmp_path, fractions=(0.3,)))


def test_pretraining_seeds_follow_the_cell_seed(tmp_path: Path) -> None:
    from dataclasses import replace

    scale = replace(CPU, pretrain_seeds=3, seeds=(0, 1, 2, 3))
    plan, planner = build_plan(ReproduceOptions(expand(["table1"]), scale, tmp_path))
    pre = sorted(s.name for s in plan if s.kind == "pretrain")
    assert pre == sorted(
        f"pretrain/nus/{m}{t}"
        for m in ("top", "also", "occ4d", "uno", "also_own")
        for t in ("", "/p1", "/p2")
    )
    seed_of = {s.name: s.params["config"]["train"]["seed"] for s in plan if s.kind == "pretrain"}
    assert seed_of["pretrain/nus/top"] == 0 and seed_of["pretrain/nus/top/p2"] == 2
    # cell seed 3 fine-tunes the encoder of pre-training seed 0, seed 1 that of seed 1
    assert plan.stages["finetune/nus/mos/top/f5/s3"].deps["init"] == "export/nus/top"
    assert plan.stages["finetune/nus/mos/top/f5/s1"].deps["init"] == "export/nus/top/p1"
    # the same test scans for every seed and init
    evs = [s for s in plan if s.kind == "evaluate"]
    assert {s.params["sample_seed"] for s in evs} == {0} and "last" in evs[0].params["metrics"]


def test_the_report_reads_only_the_records_of_stages_the_store_prunes(tmp_path: Path) -> None:
    """The report depends on every stage, but of a fine-tuning, pre-training or data stage it
    reads only the record: with no declared need it would want their pruned files, and a run
    resumed from a store would redo every finished fine-tuning."""
    plan, _ = build_plan(ReproduceOptions(expand(["all"]), CPU, tmp_path))
    for name, stage in plan.stages.items():
        want = plan.needs.get(("report", name))
        if stage.kind in ("evaluate", "cdf", "qualitative", "report"):
            assert want is None, name  # every file (all kept by the store)
        else:
            assert want == set(), name
