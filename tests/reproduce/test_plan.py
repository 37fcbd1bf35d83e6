"""The stage graph: keys change exactly for a changed stage and its dependants."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import pytest

from topmos.reproduce import describe_plan
from topmos.reproduce.dag import DONE, Plan, Stage, is_done, write_done
from topmos.reproduce.plan import ReproduceOptions, build_plan, expand, parse_overrides
from topmos.reproduce.scales import INIT_SPECS, SMOKE, UnitCosts
from topmos.reproduce.stages import StepSchedule, strip_volatile


def keys(tmp_path: Path, experiments=("all",), **kw) -> dict[str, str]:
    opts = ReproduceOptions(expand(experiments), kw.pop("scale", SMOKE), tmp_path, **kw)
    plan, _ = build_plan(opts)
    return {s.name: plan.key(s.name) for s in plan}


def changed(a: dict[str, str], b: dict[str, str]) -> set[str]:
    assert a.keys() == b.keys()
    return {n for n in a if a[n] != b[n]}


def dependants_of(tmp_path: Path, names: set[str]) -> set[str]:
    plan, _ = build_plan(ReproduceOptions(expand(["all"]), SMOKE, tmp_path))
    return set(names) | plan.dependants(names)


def test_plan_is_deterministic_and_covers_every_experiment(tmp_path: Path) -> None:
    a, b = keys(tmp_path), keys(tmp_path)
    assert a == b
    kinds = {n.split("/")[0] for n in a}
    assert kinds == {
        "data",
        "preprocess",
        "pretrain",
        "export",
        "finetune",
        "evaluate",
        "cdf",
        "qualitative",
        "report",
    }
    assert {"pretrain/nus/top", "pretrain/nus/top_overlap", "pretrain/nus/uno"} <= set(a)
    # table 1 and the appendix IoU table share their runs; table 4 reuses TOP's 5 % runs
    assert "evaluate/nus/mos/top/f5/s1" in a and "evaluate/kitti/mos/top/f50/s0" in a
    assert "finetune/nus/semseg/scratch/f50/s0" in a and "finetune/nus/probe/uno/f50/s0" in a


def test_finetune_setting_reruns_only_finetuning_and_downstream(tmp_path: Path) -> None:
    base = keys(tmp_path)
    new = keys(tmp_path, overrides=parse_overrides(["finetune.optim.lr=3e-3"]))
    diff = changed(base, new)
    fts = {n for n in base if n.startswith("finetune/")}
    assert fts <= diff
    assert diff == dependants_of(tmp_path, fts)
    assert not {n for n in diff if n.split("/")[0] in ("data", "preprocess", "pretrain", "export")}


def test_pretrain_setting_reruns_that_pretraining_and_its_users_only(tmp_path: Path) -> None:
    base = keys(tmp_path)
    new = keys(tmp_path, overrides=parse_overrides(["pretrain.optim.lr_max=0.01"]))
    diff = changed(base, new)
    pre = {n for n in base if n.startswith("pretrain/")}
    assert pre <= diff
    assert diff == dependants_of(tmp_path, pre)
    # scratch runs do not read an encoder: untouched, and so is the data and the overlap cache
    assert not {n for n in diff if "/scratch/" in n}
    assert {"data/nus", "data/kitti", "preprocess/nus", "cdf/nus"}.isdisjoint(diff)


def test_ablation_and_window_changes(tmp_path: Path) -> None:
    base = keys(tmp_path)
    # a TOP-only pretext setting changes TOP and its ablation, not the baselines
    ov = parse_overrides(["pretrain.top.pretext.free_ratio=4"])
    diff = changed(base, keys(tmp_path, overrides=ov))
    assert "pretrain/nus/top" in diff and "pretrain/nus/top_overlap" in diff
    assert "pretrain/nus/also" not in diff and "preprocess/nus" not in diff
    # the window of the overlap cache is the pre-training window: the cache follows it
    diff = changed(base, keys(tmp_path, overrides=parse_overrides(["preprocess.lambda_occ=0.8"])))
    assert diff == dependants_of(tmp_path, {"preprocess/nus"}) | {"preprocess/nus"}
    assert "pretrain/nus/also" not in diff and "pretrain/nus/top" in diff


def test_world_and_seed_change_everything_speed_settings_nothing(tmp_path: Path) -> None:
    base = keys(tmp_path)
    world = keys(tmp_path, world={"moving_vehicles_per_100m": 8.0})
    assert changed(base, world) == set(base)
    assert changed(base, keys(tmp_path, seed=3)) == set(base)
    # loader workers and threads are execution settings: no stage key changes (the report only
    # records the overrides it was given)
    ov = parse_overrides(["finetune.train.num_workers=3"])
    assert changed(base, keys(tmp_path, overrides=ov)) == {"report"}
    dump = {"train": {"num_workers": 4, "cpu_threads": 2, "progress_bar": True, "epochs": 3}}
    assert strip_volatile(dump) == {"train": {"epochs": 3}}


def test_more_seeds_add_stages_and_keep_the_old_ones(tmp_path: Path) -> None:
    base = keys(tmp_path, experiments=("table1",))
    more = keys(tmp_path, experiments=("table1",), scale=SMOKE.with_seeds(3))
    shared = set(base) & set(more)
    assert {n for n in more if n.endswith("/s2")} and not {n for n in base if n.endswith("/s2")}
    assert {n for n in shared if base[n] != more[n]} == {"report"}


def test_plan_refuses_a_stage_name_with_other_settings(tmp_path: Path) -> None:
    plan = Plan(tmp_path)
    plan.add(Stage("a", "cdf", {"x": 1}))
    plan.add(Stage("a", "cdf", {"x": 1}))  # the same stage again: shared
    with pytest.raises(ValueError, match="different settings"):
        plan.add(Stage("a", "cdf", {"x": 2}))
    with pytest.raises(ValueError, match="unknown inputs"):
        plan.add(Stage("b", "cdf", {}, {"data": "missing"}))


def test_done_marker_checks_key_and_file_sizes(tmp_path: Path) -> None:
    plan = Plan(tmp_path)
    plan.add(Stage("a", "cdf", {"x": 1}))
    folder = plan.folder("a")
    folder.mkdir(parents=True)
    (folder / "out.txt").write_text("hello")
    spec = plan.spec("a")
    write_done(folder, spec, {"out": "out.txt"}, {}, 1.0, 1.0, 0.0)
    assert is_done(folder, plan.key("a"))
    assert not is_done(folder, "another-key")
    (folder / "out.txt").write_text("changed!")
    assert not is_done(folder, plan.key("a"))
    (folder / "out.txt").write_text("hello")
    assert is_done(folder, plan.key("a"))
    (folder / "out.txt").unlink()
    assert not is_done(folder, plan.key("a"))
    (folder / DONE).write_text("{not json")
    assert not is_done(folder, plan.key("a"))
    with pytest.raises(FileNotFoundError, match="did not write"):
        write_done(folder, spec, {"out": "out.txt"}, {}, 1.0, 1.0, 0.0)


def test_estimate_critical_path_and_done_stages(tmp_path: Path) -> None:
    plan, planner = build_plan(ReproduceOptions(expand(["table1"]), SMOKE, tmp_path))
    s1 = describe_plan(plan, planner, jobs=1)
    s4 = describe_plan(plan, planner, jobs=4)
    assert s1.total_s == pytest.approx(sum(st.cost for st in plan))
    assert s4.wall_s == pytest.approx(max(s1.total_s / 4, s1.critical_s))
    assert s1.critical_s < s1.total_s
    # a finished stage costs nothing any more
    folder = plan.folder("data/nus")
    folder.mkdir(parents=True)
    write_done(folder, plan.spec("data/nus"), {}, {}, 1.0, 1.0, 0.0)
    s = describe_plan(plan, planner, jobs=1)
    assert s.total_s == pytest.approx(s1.total_s - plan.stages["data/nus"].cost)


def test_paper_scale_needs_roots_and_reports_unknown_gpu_costs(tmp_path: Path) -> None:
    from topmos.reproduce.scales import PAPER

    with pytest.raises(ValueError, match="--nuscenes"):
        build_plan(ReproduceOptions(expand(["table1"]), PAPER, tmp_path))
    opts = ReproduceOptions(
        expand(["table1", "table2"]), PAPER, tmp_path, nuscenes=tmp_path, kitti=tmp_path
    )
    plan, planner = build_plan(opts)
    s = describe_plan(plan, planner)
    assert s.total_s != s.total_s  # NaN: no GPU benchmark
    steps = {k.kind: k.units.get("steps") for k in s.kinds}
    assert steps["finetune"] and steps["pretrain"]
    costs = UnitCosts(
        source="test",
        pretrain_step={m: 1.0 for m in ("top", "also", "occ4d", "uno")},
        pretrain_overhead=0.0,
        preprocess_keyframe=0.0,
        finetune_step=0.5,
        probe_step=0.5,
        semseg_step=0.5,
        finetune_overhead=0.0,
        eval_scan=0.0,
        eval_overhead=0.0,
        read_scan=0.0,
        report=0.0,
        simulate_scan=0.0,
        reference_rays=32 * 1085,
    )  # benchmarked on full-size nuScenes scans
    plan, planner = build_plan(replace(opts, scale=replace(PAPER, costs=costs)))
    s = describe_plan(plan, planner)
    k = {k.kind: k for k in s.kinds}
    # 1 s per step at the reference batch of 2, scaled by each method's paper batch
    expected = sum(
        st.units["steps"]
        * (
            1.0
            * planner.pretrain_config(
                INIT_SPECS[st.name.split("/")[2]].method, st.name.split("/")[2]
            ).train.batch_size
            / 2
        )
        for st in plan
        if st.kind == "pretrain"
    )
    assert k["pretrain"].cost_s == pytest.approx(expected)
    assert k["pretrain"].units["steps"] > 100_000  # the paper's epochs over ~28k keyframes
    assert k["finetune"].cost_s > 0
    path = tmp_path / "costs.json"
    path.write_text(json.dumps(costs.to_dict()))
    assert UnitCosts.load(path) == costs
    path.write_text(json.dumps({"source": "x", "typo": 1}))
    with pytest.raises(ValueError, match="typo"):
        UnitCosts.load(path)


def test_step_schedule_by_hand() -> None:
    s = StepSchedule(epochs=2, min_steps=10, max_steps=30, validations=3, decay_to=0.5)
    assert s.steps(scans=4, batch=2) == 10  # 2 epochs of 2 steps, raised to the minimum
    assert s.steps(scans=20, batch=2) == 20
    assert s.steps(scans=100, batch=2) == 30
    cfg = s.apply({"train": {"batch_size": 2}, "optim": {}}, scans=20)
    assert cfg["train"]["max_steps"] == 20 and cfg["train"]["epochs"] == 2
    # 3 validations over 20 steps: every 7 steps (7, 14) and the final state (20)
    assert cfg["val_every_n_steps"] == 7
    assert cfg["optim"]["lr_decay_unit"] == "step"
    assert cfg["optim"]["lr_decay"] ** 20 == pytest.approx(0.5)
    cfg = s.apply({"train": {"batch_size": 2}}, scans=4)  # 10 steps, 2 per epoch: 5 epochs
    assert cfg["train"]["epochs"] == 5 and cfg["val_every_n_steps"] == 4  # 4, 8 and 10
    assert StepSchedule().apply({"train": {"epochs": 7}}, 3) == {"train": {"epochs": 7}}


def test_overrides() -> None:
    assert parse_overrides(["finetune.optim.lr=0.1", "pretrain.train.epochs=3"]) == {
        "finetune": [("optim.lr", 0.1)],
        "pretrain": [("train.epochs", 3)],
    }
    with pytest.raises(ValueError, match="must start with"):
        parse_overrides(["optim.lr=0.1"])
    with pytest.raises(ValueError, match="unknown experiment"):
        expand(["table9"])


def test_one_experiment_alone_shares_the_stages_of_all(tmp_path: Path) -> None:
    # `table1` run alone, then `all` (or the other way round) finds table1's stages done
    alone, every = keys(tmp_path, ("table1",)), keys(tmp_path)
    assert set(alone) - {"report"} < set(every)
    assert all(alone[n] == every[n] for n in alone if n != "report")
    assert alone["report"] != every["report"]


def test_cells_follow_the_protocol_and_pair_the_inits(tmp_path: Path) -> None:
    from topmos.reproduce.scales import CPU

    plan, planner = build_plan(ReproduceOptions(expand(["all"]), CPU, tmp_path))
    cfg = {s.name: s.params["config"] for s in plan if s.kind == "finetune"}
    nus, kitti = cfg["finetune/nus/mos/top/f10/s1"], cfg["finetune/kitti/mos/top/f10/s1"]
    assert (nus["fewshot"]["unit"], nus["fewshot"]["fraction_of"]) == ("sequence", "train")
    assert (kitti["fewshot"]["unit"], kitti["fewshot"]["fraction_of"]) == ("scan", "train")
    assert kitti["data"]["window"]["stride"] == 5 and kitti["data"]["window"]["full_window"]
    assert cfg["finetune/nus/semseg/uno/f10/s2"]["task"] == "semseg"
    # paired design: one cell and seed, the same settings (so the same subset) for every init
    for tail in ("nus/mos/{}/f5/s2", "kitti/mos/{}/f20/s0", "nus/semseg/{}/f10/s1"):
        runs = [cfg["finetune/" + tail.format(i)] for i in ("scratch", "top", "also", "uno")]
        assert all(r == runs[0] for r in runs) and runs[0]["fewshot"]["seed"] == int(tail[-1])
    assert cfg["finetune/nus/mos/top/f5/s0"] != cfg["finetune/nus/mos/top/f5/s1"]


def test_paper_scale_transfer_takes_the_kitti_profile(tmp_path: Path) -> None:
    from topmos.config import build
    from topmos.reproduce.scales import PAPER

    opts = ReproduceOptions(
        expand(["table2"]), PAPER, tmp_path, nuscenes=tmp_path / "n", kitti=tmp_path / "k"
    )
    plan, _ = build_plan(opts)
    got = plan.stages["finetune/kitti/mos/top/f10/s0"].params["config"]
    want = build("finetune", "kitti").model_dump(mode="json")
    assert got["train"]["epochs"] == want["train"]["epochs"] == 300
    assert got["train"]["batch_size"] == want["train"]["batch_size"] == 2
    assert got["fewshot"]["unit"] == "scan" and got["data"]["window"]["stride"] == 5


def test_own_input_rows_of_tables_1_and_2(tmp_path: Path) -> None:
    """ALSO with its own inputs (the source is nuScenes-like: intensity) and a scratch row with
    the same inputs, in Table 1 and Table 2 only; everything else of ALSO unchanged."""
    plan, _ = build_plan(ReproduceOptions(expand(["all"]), SMOKE, tmp_path))
    pre = {s.name: s.params["config"] for s in plan if s.kind == "pretrain"}
    own, paper = pre["pretrain/nus/also_own"], pre["pretrain/nus/also"]
    assert own["method"] == "also" and own["model"]["input_features"] == "intensity"
    assert paper["model"]["input_features"] == "constant"
    del own["model"]["input_features"], paper["model"]["input_features"]
    assert own == paper
    ft = {s.name: s for s in plan if s.kind == "finetune"}
    for target in ("nus", "kitti"):
        cell = f"finetune/{target}/mos/{{}}/f50/s0"
        rows = {i: ft[cell.format(i)] for i in ("scratch", "also", "scratch_own", "also_own")}
        inputs = {i: r.params["config"]["model"]["input_features"] for i, r in rows.items()}
        assert inputs == {
            "scratch": "constant",
            "also": "constant",
            "scratch_own": "intensity",
            "also_own": "intensity",
        }
        assert "init" not in rows["scratch_own"].deps
        assert rows["also_own"].deps["init"] == "export/nus/also_own"
    assert not any("/semseg/also_own/" in n or "/probe/scratch_own/" in n for n in ft)
