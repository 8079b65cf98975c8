"""What the dashboard's browser tests share: the Chromium they drive, answering the page's API
token prompt, and reading the API the page shows, to check what the page did."""

from __future__ import annotations

import json
import os
import shutil
import urllib.request
from typing import Any

import pytest


def chromium_or_skip() -> str:
    """The Chromium to drive; without one, a skip of the calling test module (a failure under
    CI, where `make test` installs it)."""
    chromium = shutil.which("chromium") or shutil.which("chromium-browser")
    if chromium is None:
        if os.environ.get("CI"):
            pytest.fail("chromium is missing: `make test` installs it as root", pytrace=False)
        pytest.skip("chromium is not installed (apt-get install chromium)", allow_module_level=True)
    return chromium


def get_json(url: str) -> Any:
    """The JSON body of a GET of `url`."""
    with urllib.request.urlopen(url, timeout=5) as response:
        return json.loads(response.read())


def answer_token_prompt(page: Any, token: str) -> None:
    """Wait for the page's token dialog and give it `token`."""
    page.locator("#token-dialog").wait_for(state="visible")
    page.fill("#token-input", token)
    page.click("#token-save")
