"""The web dashboard that `pds api` serves at `/ui/`: static files, no build step."""

from __future__ import annotations

from pathlib import Path

DASHBOARD_DIR = Path(__file__).parent / "dashboard"
"""index.html, app.js and style.css."""
