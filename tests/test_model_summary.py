"""The paper config builds on the meta device with Qwen3-VL-2B's exact parameter counts (docs/design.md "Paper-size model")."""

from __future__ import annotations

from model.summary import build_on_meta, main, parameter_counts

QWEN3_VL_2B = 2_127_532_032
QWEN3_VL_2B_VISION = 406_957_056


def test_paper_config_has_qwen3_vl_2b_sizes_on_meta(capsys):
    model = build_on_meta("paper")
    assert model.vlm.queries.is_meta and all(p.is_meta for p in model.parameters())
    counts = parameter_counts(model)
    assert counts["vlm"] == QWEN3_VL_2B
    assert counts["vlm.vision"] == QWEN3_VL_2B_VISION
    assert counts["vlm.vision"] + counts["vlm.language_model"] == counts["vlm"]
    cfg = model.cfg
    assert counts["vlm.queries"] == cfg.horizon * cfg.queries_per_step * 2048
    parts = counts["vlm"] + counts["vlm.queries"] + counts["world_model"] + counts["action_head"]
    assert counts["total"] == parts  # the normaliser holds buffers only
    main(["paper"])
    printed = capsys.readouterr().out
    assert "2,127,532,032" in printed and "406,957,056" in printed
