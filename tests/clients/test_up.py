"""`pds up` starts the whole local deployment and stops all of it on SIGTERM."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

from tests.conftest import free_port


def _get(url: str) -> dict:
    with urllib.request.urlopen(url, timeout=5) as response:
        return json.loads(response.read())


def test_up_serves_the_api_dashboard_and_viewer_and_stops_cleanly(tmp_path: Path) -> None:
    api_port, zenoh_port, viz_port, zmq_port = free_port(), free_port(), free_port(), free_port()
    process = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "pds.clients.cli",
            "up",
            "--api-port",
            str(api_port),
            "--zenoh-port",
            str(zenoh_port),
            "--viz-port",
            str(viz_port),
            "--zmq-port",
            str(zmq_port),
            "--db",
            str(tmp_path / "tasks.sqlite3"),
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    try:
        assert process.stdout is not None
        lines = []
        deadline = time.monotonic() + 90
        while not any("Ctrl-C stops everything" in line for line in lines):
            assert time.monotonic() < deadline and process.poll() is None, lines
            lines.append(process.stdout.readline())
        printed = "".join(lines)
        assert f"http://127.0.0.1:{api_port}/ui/" in printed and "API token" in printed
        viewer = f"http://127.0.0.1:{viz_port}/static/"
        assert viewer in printed
        base = f"http://127.0.0.1:{api_port}"
        assert _get(f"{base}/healthz") == {"status": "ok"}
        assert _get(f"{base}/v1/config")["meshcat_url"] == viewer
        with urllib.request.urlopen(f"{base}/ui/", timeout=5) as page:
            assert b"pds dashboard" in page.read()
        with urllib.request.urlopen(viewer, timeout=5) as page:
            assert b"<html" in page.read().lower()
        deadline = time.monotonic() + 10
        while _get(f"{base}/v1/robots")["data"] != ["arm1"]:
            assert time.monotonic() < deadline
            time.sleep(0.2)
    finally:
        process.send_signal(signal.SIGTERM)
        output, _ = process.communicate(timeout=30)
    assert process.returncode == 0, output
    assert "pds up: stopped" in output
    leftovers = subprocess.run(
        ["pgrep", "-f", f"--zenoh-port {zenoh_port}|tcp/127.0.0.1:{zenoh_port}"],
        capture_output=True,
        text=True,
        check=False,
    )
    assert leftovers.stdout.strip() == ""
