"""The report renders in a real browser: headless Chromium screenshots it and dumps its DOM.

Slow (a twin scan and a browser start) and skipped where ``/usr/bin/chromium`` is absent (CI
does not install it). Chromium runs in its own session with its own profile folder, its output
goes to files (no pipes), each run has a timeout, and its whole process group is killed after.
"""

from __future__ import annotations

import os
import re
import shutil
import signal
import subprocess
from pathlib import Path

import numpy as np
import pytest

from oralscan.runtime.report import SECTIONS, write_report

from test_service_twin import twin_scan

CHROMIUM = Path("/usr/bin/chromium")
FLAGS = ("--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
         "--disable-background-networking", "--disable-component-update", "--disable-sync",
         "--hide-scrollbars", "--window-size=1200,2600")

pytestmark = [pytest.mark.slow,
              pytest.mark.skipif(not CHROMIUM.exists(), reason="needs /usr/bin/chromium (not in CI)")]


def _chromium(args: list[str], work: Path, out_name: str, timeout_s: float = 90.0) -> Path:
    """Run Chromium once with ``args``; stdout and stderr to files in ``work``; returns stdout's."""
    profile = work / f"profile-{out_name}"
    profile.mkdir()
    out, err = work / out_name, work / f"{out_name}.stderr"
    with open(out, "wb") as fo, open(err, "wb") as fe:
        proc = subprocess.Popen([str(CHROMIUM), *FLAGS, f"--user-data-dir={profile}", *args],
                                stdin=subprocess.DEVNULL, stdout=fo, stderr=fe, start_new_session=True)
        try:
            rc = proc.wait(timeout=timeout_s)
        finally:
            try:
                os.killpg(proc.pid, signal.SIGKILL)         # the browser and every helper it started
            except ProcessLookupError:
                pass
            proc.wait(timeout=10)
    assert rc == 0, err.read_text(errors="replace")[-2000:]
    return out


def test_report_renders_in_headless_chromium(tmp_path: Path):
    run_dir = tmp_path / "run"
    shutil.copytree(twin_scan().run_dir, run_dir)
    page = write_report(run_dir)
    url = page.resolve().as_uri()
    shot = tmp_path / "report.png"
    _chromium([f"--screenshot={shot}", url], tmp_path, "screenshot.out")
    assert shot.stat().st_size > 10_000 and shot.read_bytes().startswith(b"\x89PNG\r\n\x1a\n")
    import matplotlib.image
    pixels = matplotlib.image.imread(shot)
    assert pixels.shape[0] >= 2000 and pixels.shape[1] >= 1000
    assert np.std(pixels[..., :3]) > 0.05                  # drawn, not a blank page
    # the page as the browser parsed it: every section, the tooth chips, the pictures
    dom = _chromium(["--dump-dom", url], tmp_path, "dom.html").read_text(encoding="utf-8", errors="replace")
    assert re.findall(r'<section id="([a-z\-]+)">', dom) == list(SECTIONS)
    assert len(re.findall(r'class="tooth (?:covered|thin|missed)" data-tooth="\d+"', dom)) >= 10
    assert 'id="region-table"' in dom
    assert len(re.findall(r'<img src="data:image/png;base64,', dom)) == 6
