"""`topmos demo`, shrunken: every stage runs end to end and the table and picture come out."""

from __future__ import annotations

import io
import json
from dataclasses import replace

import pytest
from rich.console import Console

from topmos.pipelines.demo import DISCLAIMER, QUICK, run_demo


@pytest.mark.slow
def test_demo_runs_end_to_end(tmp_path):
    settings = replace(
        QUICK,
        progress=False,
        finetune_epochs=1,
        val_max_scans=2,
        test_max_scans=2,
        overrides_finetune=("data.max_samples=4",),  # 2 fine-tuning steps per run
    )
    buf = io.StringIO()
    console = Console(file=buf, width=140, color_system=None)
    res = run_demo(tmp_path / "demo", settings, console=console)
    text = buf.getvalue()
    # four columns: scratch / TOP, each under both selection metrics
    assert len(res.reports) == 4
    assert {k.split("\n")[0] for k in res.reports} == {"scratch", "TOP"}
    for r in res.reports.values():
        assert r.num_scans == 2 and r.num_objects > 0  # the test scans hold moving objects
    assert "Recall_obj" in text and "IoU_w/o" in text and DISCLAIMER.split(":")[0] in text
    assert res.picture is not None and res.picture.stat().st_size > 10_000
    assert str(res.picture) in text.replace("\n", "")
    out = tmp_path / "demo"
    assert (out / "encoder_top.pt").is_file()
    summary = json.loads((out / "demo_summary.json").read_text())
    assert summary["labelled_scenes"] == res.labelled and len(res.labelled) == 1
    assert not set(summary["labelled_scenes"]) & set(summary["test_scenes"])
    assert not set(summary["validation_scenes"]) & set(summary["labelled_scenes"])
    # both runs fine-tuned on the same subset with the same settings; only the init differs
    top = json.loads((out / "finetune_top" / "fewshot.json").read_text())
    scratch = json.loads((out / "finetune_scratch" / "fewshot.json").read_text())
    assert top["train"] == scratch["train"] and top["val"] == scratch["val"]
    assert top["init_kind"] == "encoder export" and scratch["init"] is None
    assert (out / "finetune_top" / "config.yaml").read_text() == (
        out / "finetune_scratch" / "config.yaml"
    ).read_text()
    with pytest.raises(FileExistsError, match="not empty"):
        run_demo(out, settings, console=console)
