"""``benchmarks/pretext_quality.py``: its trivial predictors on hand-built cases (they use no
model), and the script end to end on a tiny run."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

SCRIPT = Path(__file__).parents[2] / "benchmarks" / "pretext_quality.py"
sys.path.insert(0, str(SCRIPT.parent))
import pretext_quality as pq  # noqa: E402

LOWER, UPPER, CELL = (0.0, 0.0, 0.0), (10.0, 10.0, 2.0), 1.0


def test_class_prior_is_the_best_constant():
    train = np.array([0, 0, 0, 1, 1])  # majority: free
    held = np.array([1, 1, 0, 0])
    p = pq.class_prior(train, held)
    assert p["majority"] == 0 and p["accuracy"] == 0.5 and p["iou_occupied"] == 0.5
    # every constant's accuracy / IoU of the occupied class, by brute force
    for c in (0, 1):
        s = pq.binary_scores(np.full(4, c == 1), held == 1)
        assert s["iou_occupied"] <= p["iou_occupied"]
    three = pq.class_prior(np.array([2, 2, 1, 0]), np.array([2, 1, 1, 1, 0]), occupied=1)
    assert three["majority"] == 2 and three["accuracy"] == 0.2 and three["iou_occupied"] == 0.6


def test_binary_scores_by_hand():
    s = pq.binary_scores(np.array([1, 1, 0, 0, 1], bool), np.array([1, 0, 0, 1, 1], bool))
    assert s["accuracy"] == pytest.approx(3 / 5) and s["iou_occupied"] == pytest.approx(2 / 4)


def _depth(origin, end, observed):
    return pq.last_observed_depth(
        np.asarray(origin, float), np.asarray(end, float), np.asarray(observed, float),
        LOWER, UPPER, CELL,
    )  # fmt: skip


def test_last_observed_depth_stops_at_the_first_occupied_cell():
    # a wall cell (5, 0, 0) and one behind it (7, 0, 0); the ray along +x at y = z = 0.5
    d = _depth([[0.5, 0.5, 0.5]], [[9.5, 0.5, 0.5]], [[5.5, 0.5, 0.5], [7.2, 0.3, 0.9]])
    assert d["valid"][0] and d["entry"][0] == pytest.approx(4.5) and d["exit"][0] == 5.5
    assert d["target"][0] == pytest.approx(9.0)


def test_last_observed_depth_diagonal_and_misses():
    s2 = np.sqrt(2.0)
    origin = [[0.5, 0.5, 1.5], [0.5, 0.5, 1.5], [0.5, 0.5, 1.5], [-5.0, 0.5, 0.5]]
    end = [[6.5, 6.5, 1.5], [0.5, 9.5, 1.5], [0.5, 30.5, 1.5], [-1.0, 0.5, 0.5]]
    # (3, 3, 1) is met by the diagonal; nothing on the +y rays; the 4th ray ends before the grid
    d = _depth(origin, end, [[3.5, 3.5, 1.5]])
    assert d["entry"][0] == pytest.approx(2.5 * s2) and d["exit"][0] == pytest.approx(3.5 * s2)
    assert d["target"][0] == pytest.approx(6 * s2)
    # no occupied cell: the ray ends at the grid exit (y = 10), the target is clipped there too
    assert d["entry"][1] == d["exit"][1] == pytest.approx(9.5)
    assert d["target"][1] == pytest.approx(9.0) and d["target"][2] == pytest.approx(9.5)
    assert list(d["valid"]) == [True, True, True, False]


def test_last_observed_depth_from_outside_the_grid():
    # enters at x = 0 (distance 2), occupied cell (1, 4, 0): entry 3, exit 4
    d = _depth([[-2.0, 4.5, 0.5]], [[8.0, 4.5, 0.5]], [[1.5, 4.5, 0.2], [50.0, 4.5, 0.2]])
    assert d["entry"][0] == pytest.approx(3.0) and d["exit"][0] == pytest.approx(4.0)
    assert d["target"][0] == pytest.approx(10.0)


def test_last_observed_depth_agrees_with_the_renderer_on_hard_occupancy():
    """Cross-check with the model-side renderer (not used by the predictor): a very dense
    density in the observed cells renders the exit-face depth."""
    import torch

    from topmos.geometry.grid import BoxGrid
    from topmos.models.render import render_depth

    rng = np.random.default_rng(0)
    observed = rng.uniform([0, 0, 0], [10, 10, 2], size=(15, 3))
    origin = np.tile([[5.1, 5.2, 1.0]], (40, 1))
    end = origin + rng.normal(size=(40, 3)) * 6
    d = _depth(origin, end, observed)
    grid = BoxGrid(LOWER, UPPER, CELL)
    sigma = torch.tensor(grid.occupancy(observed)[None].astype(np.float64) * 1e4)
    r = render_depth(sigma, torch.tensor(origin), torch.tensor(end), grid)
    np.testing.assert_array_equal(r.valid.numpy(), d["valid"])
    v = d["valid"]
    np.testing.assert_allclose(r.target.numpy()[v], d["target"][v], atol=1e-6)
    np.testing.assert_allclose(r.depth.numpy()[v], d["exit"][v], atol=2e-2)


def test_trivial_predictors_run_without_topmos_or_torch():
    """The bars are computed independently of the models: with ``topmos`` and ``torch`` made
    unimportable the script's predictors still give the hand-computed values."""
    code = (
        "import sys; sys.modules['topmos'] = None; sys.modules['torch'] = None\n"
        f"sys.path.insert(0, {str(SCRIPT.parent)!r})\n"
        "import numpy as np, pretext_quality as pq\n"
        "p = pq.class_prior(np.array([0, 0, 1]), np.array([1, 1, 0, 0]))\n"
        "assert (p['accuracy'], p['iou_occupied']) == (0.5, 0.5), p\n"
        "d = pq.last_observed_depth(np.array([[0.5, 0.5, 0.5]]), np.array([[9.5, 0.5, 0.5]]),\n"
        "    np.array([[4.2, 0.3, 0.7]]), (0, 0, 0), (10, 10, 2), 1.0)\n"
        "assert np.allclose([d['entry'][0], d['exit'][0]], [3.5, 4.5]), d\n"
        "print('ok')\n"
    )
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert proc.returncode == 0 and proc.stdout.strip() == "ok", proc.stderr[-2000:]


@pytest.mark.slow
def test_the_script_runs_every_method(tmp_path):
    out = tmp_path / "q.json"
    cmd = [
        sys.executable, str(SCRIPT), "--seeds", "0", "--steps", "1", "--keyframes", "9",
        "--train-streets", "1", "--eval-streets", "1", "--eval-keyframes", "1", "--thin", "6",
        "--extent", "20", "--n-input", "2", "--n-adjacent", "2", "--coverage-streets", "1",
        "--coverage-preset", "nuscenes-small", "--engine", "torch", "--json", str(out),
        "--set", "model.out_dim=16",
    ]  # fmt: skip
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=900)
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-3000:]
    res = json.loads(out.read_text())
    assert {r["method"] for r in res["quality"]} == set(pq.METHODS)
    for r in res["quality"]:
        assert set(r["score"]) <= set(r["trivial"]) and r["n"] > 0
        assert all(np.isfinite(v) for v in r["score"].values())
    assert {(c["profile"], c["method"]) for c in res["coverage"]} == {
        (p, m) for p in ("cpu-small", "paper") for m in ("occ4d", "uno")
    }
    for c in res["coverage"]:
        assert c["after_radius"] > c["before_radius"] and 0 <= c["after"] <= c["before"] <= 1
    assert "beats" in proc.stdout and "coverage" in proc.stdout


def test_also_own_is_also_with_the_layouts_own_inputs():
    import argparse

    args = argparse.Namespace(
        n_input=3, n_adjacent=3, extent=40.0, engine="torch", batch=2, set=[], preset=""
    )
    for preset, inputs in (("nuscenes-small", "intensity"), ("kitti-64-small", "xyz_intensity")):
        args.preset = preset
        own, also = pq.method_overrides(args, "also_own"), pq.method_overrides(args, "also")
        assert "method=also" in own and f"model.input_features={inputs}" in own
        assert [s for s in own if not s.startswith("model.input_features")] == also


def test_summarise_counts_the_seeds_that_beat_the_bar_per_step(tmp_path, capsys):
    def row(seed, step, acc):
        return {"method": "also", "seed": seed, "step": step, "score": {"accuracy": acc},
                "trivial": {"accuracy": 0.6}, "s_per_step": 1.0}  # fmt: skip

    rows = [row(0, 200, 0.7), row(1, 200, 0.5), row(0, 250, 0.8), row(1, 250, 0.9)]
    (tmp_path / "a.json").write_text(json.dumps({"quality": rows[:2]}))
    (tmp_path / "b.json").write_text(json.dumps({"quality": rows[2:]}))
    proc = subprocess.run(
        [sys.executable, str(SCRIPT), "--summarise", str(tmp_path / "a.json"), str(tmp_path / "b.json")],
        capture_output=True, text=True,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr[-2000:]
    lines = [ln.split() for ln in proc.stdout.splitlines()[1:]]
    assert [(ln[1], ln[3], ln[7]) for ln in lines] == [
        ("200", "0.6000", "1/2"),
        ("250", "0.8500", "2/2"),
    ]


def test_confusion_counts_true_rows_and_predicted_columns():
    got = pq.confusion(np.array([0, 2, 2, 1, 0]), np.array([0, 2, 1, 1, 2]), 3)
    assert got == [[1, 0, 0], [0, 1, 1], [1, 0, 1]]
