"""``oralscan-train`` progress: every phase (BC, DAgger, PPO) prints lines with an ETA while it
runs, "—" instead of NaN before an episode ends, and rsl-rl's model dump only with --verbose.

Asserts which lines arrive and in what order, never their timing.
"""

from __future__ import annotations

import io
import re

import pytest

from oralscan.policy_models.train import BCConfig, PhaseProgress, train

from test_train import tiny


def test_phase_progress_prints_an_eta_and_throttles():
    out = io.StringIO()
    bar = PhaseProgress("bc", 4, "episodes", stream=out, interval_s=3600.0)
    bar.update(0, "collect", force=True)
    for k in range(1, 40):
        bar.update(k / 10, "collect")                  # within the interval: no line
    bar.update(2, "collect", force=True)
    lines = out.getvalue().splitlines()
    assert len(lines) == 2 and bar.lines == 2
    assert lines[0].startswith("[bc] collect 0/4 episodes, ") and "left" not in lines[0]
    assert re.match(r"^\[bc\] collect 2/4 episodes, \d+ s, ~\d+ s left$", lines[1])
    silent = PhaseProgress("ppo", 2, "updates", enabled=False, stream=out)
    silent.update(1, force=True)
    assert silent.lines == 0


def test_every_phase_reports_and_the_model_print_is_verbose_only(tmp_path, capsys):
    bc = BCConfig(episodes=1, epochs=1, batch_size=4, dagger_rounds=1, dagger_episodes=1, dagger_epochs=1)
    train(tiny(bc=bc, max_iterations=1), tmp_path, export=False, tensorboard=False, progress=True)
    text = capsys.readouterr().out
    phases = [m.group(1) for m in re.finditer(r"^\[(\w+)\] (collect|fit|updated) ", text, re.M)]
    # in order: cloning collects then fits, the DAgger round likewise, then PPO
    order = [p for i, p in enumerate(phases) if i == 0 or phases[i - 1] != p]
    assert order == ["bc", "dagger1", "ppo"], text
    for phase in ("bc", "dagger1"):
        assert re.search(rf"^\[{phase}\] collect 1/1 episodes, \d+ s, ~\d+ s left$", text, re.M), text
        assert re.search(rf"^\[{phase}\] fit (\d+)/\1 batches, ", text, re.M), text
    assert re.search(r"^\[ppo\] updated 1/1 updates, \d+ s, ~\d+ s left  steps 8 ", text, re.M), text
    assert "nan" not in text
    assert "Actor Model" not in text and "Critic Model" not in text


@pytest.mark.slow
def test_verbose_shows_the_model(tmp_path, capsys):
    train(tiny(max_iterations=1), tmp_path, export=False, tensorboard=False, progress=False, verbose=True)
    assert "Actor Model" in capsys.readouterr().out
