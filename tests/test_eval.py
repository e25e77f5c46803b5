"""oralscan-eval: arguments, jaw sets, and an end-to-end run whose report equals the metrics
recomputed from the saved reconstructions."""

import json

import numpy as np
import pytest

from oralscan.policy_models import eval as ev
from oralscan.policy_models.export import export_random_policy
from oralscan.runtime.recorder import read_messages
from oralscan.sim_twin.jaws import export_teeth3ds, generate_jaw, spec_ids


def test_parse_policy_accepts_the_documented_forms_only():
    assert ev.parse_policy("dense-sweep") == ("dense-sweep", None)
    assert ev.parse_policy("onnx:/a/b.onnx") == ("onnx", "/a/b.onnx")
    assert ev.parse_policy("random-net") == ("random-net", "0")
    assert ev.parse_policy("random-net:7") == ("random-net", "7")
    for bad in ("onnx:", "nbv", "random-net:x", ""):
        with pytest.raises(ValueError, match="--policy"):
            ev.parse_policy(bad)


def test_jaw_sets(tmp_path):
    held = ev.jaw_refs("held-out")
    assert [r.jaw_id for r in held] == spec_ids("held-out")
    assert held[0].build().id == "gen10000_lower"
    jaw = generate_jaw(3, "lower")              # id gen00003_lower
    obj, _ = export_teeth3ds(jaw, tmp_path)
    refs = ev.jaw_refs(str(tmp_path))
    assert [(r.jaw_id, r.path) for r in refs] == [("gen00003_lower", str(obj))]
    assert refs[0].build().tooth_ids == jaw.tooth_ids
    with pytest.raises(ValueError, match="--jaws"):
        ev.jaw_refs(str(tmp_path / "missing"))


def test_bad_arguments_fail_with_a_message(capsys, tmp_path):
    assert ev.main(["--policy", "nope", "--out", str(tmp_path)]) == 2
    assert "nope" in capsys.readouterr().err
    assert ev.main(["--policy", "hold", "--episodes", "0", "--out", str(tmp_path)]) == 2
    assert ev.main(["--policy", f"onnx:{tmp_path / 'missing.onnx'}", "--episodes", "1", "--out", str(tmp_path)]) == 2
    assert "does not exist" in capsys.readouterr().err


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    """One end-to-end evaluation: a planner, the do-nothing floor and a real ONNX network."""
    out = tmp_path_factory.mktemp("eval")
    onnx = export_random_policy(out / "net.onnx", seed=3)
    argv = ["--policy", "nbv-frontier", "--policy", "hold", "--policy", f"onnx:{onnx}", "--jaws", "held-out",
            "--episodes", "1", "--horizon", "8", "--out", str(out), "--mcap", "--quiet"]
    assert ev.main(argv) == 0
    return out, json.loads((out / "report.json").read_text())


def test_report_numbers_equal_metrics_recomputed_from_the_saved_reconstruction(run):
    out, report = run
    assert len(report["episodes"]) == 3
    jaws = {r.jaw_id: r.build() for r in ev.jaw_refs("held-out")[:1]}
    for row in report["episodes"]:
        m = ev.recompute_metrics(out / row["npz"], jaws[row["jaw"]], report["settings"]["reference_spacing"])
        assert m.chamfer == row["cd"]
        assert m.avg_coverage == row["avg_cov"]
        assert m.q10 == row["q10"]
        assert m.auc == row["auc"]
        assert m.success == row["success"]
        assert m.executed_steps == row["executed_steps"] == 8
        assert m.termination == row["termination"] == "horizon"
        assert list(m.per_tooth) == row["per_tooth"]
        # the c̄ history ends at the final Avg. Cov.
        assert row["c_bar"][-1] == pytest.approx(row["avg_cov"], abs=1e-12)


def test_report_records_the_settings_and_aggregates(run):
    out, report = run
    s = report["settings"]
    assert s["horizon"] == 8 and s["tau_cov"] == 0.0003 and s["episodes"] == 1 and s["jaws"] == "held-out"
    assert report["rollout_config"]["session"]["horizon"] == 8
    assert report["rollout_config"]["coverage"]["gate"] == "none"
    agg = report["aggregate"]
    assert set(agg) == {"nbv-frontier", "hold", next(k for k in agg if k.startswith("onnx:"))}
    rows = [r for r in report["episodes"] if r["policy"] == "hold"]
    assert agg["hold"]["avg_cov"] == pytest.approx(100 * np.mean([r["avg_cov"] for r in rows]))
    assert agg["nbv-frontier"]["avg_cov"] > agg["hold"]["avg_cov"]
    assert agg["hold"]["term_horizon"] == 1 and agg["hold"]["episodes"] == 1


def test_markdown_plot_and_mcap_are_written(run):
    out, report = run
    md = (out / "report.md").read_text()
    assert "| Method | CD (L2) m | Avg. Cov. (%)" in md and "paper: Surface-Frontier NBV" in md and "21.69" in md
    assert (out / "eval_coverage.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    row = report["episodes"][0]
    msgs = list(read_messages(out / row["mcap"]))
    topics = [m.topic for m in msgs]
    assert topics.count("/oralscan/runtime/policy_step") == row["executed_steps"]
    assert topics.count("/oralscan/scanner/depth") == row["executed_steps"]
    assert topics.count("/oralscan/runtime/cloud") == 1
    assert topics.count("/oralscan/arm/joint_states") > row["executed_steps"]


def test_tables_put_the_paper_rows_beside_ours():
    agg = {"dense-sweep": {"episodes": 10, "cd": 0.001, "avg_cov": 50.0, "q10": 4.0, "auc": 0.4, "success": 0,
                           "executed_steps": 150.0, "term_success": 0, "term_horizon": 10, "term_far": 0,
                           "policy_ms_p95": 1.0}}
    text = ev.format_tables(agg)
    lines = text.splitlines()
    i = next(k for k, line in enumerate(lines) if line.startswith("dense-sweep"))
    assert "paper: Anatomy-Guided Dense Sweep" in lines[i + 1] and "47.28" in lines[i + 1]
    assert "0 / 10" in lines[i] and "92.58" in text


def test_the_planned_teacher_row_is_marked_privileged():
    assert ev.parse_policy("planned-teacher") == ("planned-teacher", None)
    row = {"episodes": 1, "cd": 0.001, "avg_cov": 80.0, "q10": 70.0, "auc": 0.6, "success": 0,
           "executed_steps": 150.0, "term_success": 0, "term_horizon": 1, "term_far": 0, "policy_ms_p95": 5.0}
    lines = ev.format_tables({"planned-teacher": row, "hold": row}).splitlines()
    assert sum(line.startswith("planned-teacher (privileged)") for line in lines) == 2     # both tables
    assert not any("hold (privileged)" in line for line in lines)


@pytest.mark.slow
def test_parallel_episodes_equal_serial_ones(tmp_path):
    argv = ["--policy", "nbv-volumetric", "--jaws", "held-out", "--episodes", "2", "--horizon", "6", "--quiet"]
    assert ev.main(argv + ["--out", str(tmp_path / "a"), "--jobs", "1"]) == 0
    assert ev.main(argv + ["--out", str(tmp_path / "b"), "--jobs", "2"]) == 0
    a = json.loads((tmp_path / "a" / "report.json").read_text())["episodes"]
    b = json.loads((tmp_path / "b" / "report.json").read_text())["episodes"]
    for x, y in zip(a, b):
        assert (x["jaw"], x["cd"], x["avg_cov"], x["auc"], x["c_bar"]) == (y["jaw"], y["cd"], y["avg_cov"], y["auc"], y["c_bar"])


def test_the_ceiling_row_is_marked_privileged_and_runs_unlimited():
    row = {"episodes": 2, "cd": 0.001, "avg_cov": 90.0, "q10": 80.0, "auc": 0.6, "success": 1,
           "executed_steps": 40.0, "term_success": 1, "term_horizon": 1, "term_far": 0, "policy_ms_p95": 1.0}
    text = ev.format_tables({"view-cover": row})
    assert text.count("view-cover (privileged)") == 2          # main and termination tables
    assert ev.parse_policy("view-cover") == ("view-cover", None)
    from oralscan.policy_models.baselines import unlimited_rollout_config
    from oralscan.sim_twin.rollout import RolloutConfig
    base = RolloutConfig()
    cfg = unlimited_rollout_config(base)
    assert cfg.session.action_clip * 0.01 >= 0.5 and cfg.gate.max_wait > base.gate.max_wait
    assert cfg.arm.ik_max_iters > base.arm.ik_max_iters and cfg.workspace == base.workspace
    assert base.shield.enabled and not cfg.shield.enabled       # a jump is not a path the shield checks


@pytest.mark.slow
def test_view_cover_reaches_its_planned_views(tmp_path):
    """One short ceiling episode: each decision jumps to a planned view, and it covers more than
    the dense sweep's first steps could."""
    argv = ["--policy", "view-cover", "--jaws", "held-out", "--episodes", "1", "--horizon", "20", "--quiet",
            "--out", str(tmp_path)]
    assert ev.main(argv) == 0
    (row,) = json.loads((tmp_path / "report.json").read_text())["episodes"]
    assert row["invalid_actions"] == 0 and row["clamped_steps"] == 0 and row["shield_events"] == 0
    assert row["avg_cov"] > 0.3
