"""The dashboard with a contact task, in a real headless Chromium: the measured normal force
plotted against the desired one, and the force setpoint changed from the page."""

from __future__ import annotations

import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest

from pds.clients.bench.viz import CHROMIUM_ARGS
from tests.api.test_api_contact import (
    ROBOT,
    TOKEN,
    hovering_over_the_table,
    switch_to_polishing,
)
from tests.conftest import REPO_ROOT, Credentials
from tests.web.dashboard_page import answer_token_prompt, chromium_or_skip

playwright_api = pytest.importorskip("playwright.sync_api")
CHROMIUM = chromium_or_skip()

ARTIFACTS = REPO_ROOT / "test-artifacts"


@pytest.fixture
def polishing(tmp_path: Path, credentials: Credentials) -> Iterator[str]:
    """A controller on the table scene running the polishing task, switched to over REST from
    a hover above it, and the API serving the dashboard: its base URL."""
    with hovering_over_the_table(tmp_path, credentials) as client:
        switch_to_polishing(client)
        yield str(client.base_url).rstrip("/")


def test_the_dashboard_plots_the_contact_force_and_sets_it(polishing: str) -> None:
    with playwright_api.sync_playwright() as playwright:
        browser = playwright.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
        page: Any = browser.new_page(viewport={"width": 1400, "height": 1100})
        errors: list[str] = []
        page.on("pageerror", lambda error: errors.append(str(error)))
        page.goto(f"{polishing}/")
        page.wait_for_selector("#contact-figure:not([hidden])", timeout=15_000)
        page.wait_for_function(
            "Number(document.querySelector('#plot-contact').dataset.samples) > 20"
        )
        page.wait_for_function(
            "/^(9|10)\\.\\d+ N measured, 10\\.00 N asked$/"
            ".test(document.querySelector('#contact-value').textContent)",
            timeout=15_000,
        )
        page.fill("#contact-force", "20")
        page.click("#contact-send")
        answer_token_prompt(page, TOKEN)
        page.wait_for_function(
            "document.querySelector('#contact-message').textContent === "
            "'contact force set to 20 N'",
            timeout=15_000,
        )
        page.wait_for_function(
            "/^(19|20)\\.\\d+ N measured, 20\\.00 N asked$/"
            ".test(document.querySelector('#contact-value').textContent)",
            timeout=15_000,
        )
        time.sleep(1.0)  # a second of the new setpoint on the plot
        ARTIFACTS.mkdir(exist_ok=True)
        page.locator("#plots").screenshot(path=str(ARTIFACTS / "dashboard-contact.png"))
        browser.close()
    assert errors == [], errors
    task = httpx.get(f"{polishing}/v1/robots/{ROBOT}/task").json()["task"]
    assert task["contact"]["force_N"] == 20.0
