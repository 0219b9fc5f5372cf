"""Driving the real Viser client in Debian Chromium with Playwright.

The client's test hooks on `window` (`__viserSceneTree`, `__viserMutable`) are undocumented:
every use of them is in this one module.
"""

from __future__ import annotations

import contextlib  # noqa: F401
from collections.abc import Iterator
from pathlib import Path

CHROMIUM = "/usr/bin/chromium"
FLAGS = [
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--enable-unsafe-swiftshader",
]


def chromium_available() -> bool:
    return Path(CHROMIUM).exists()


@contextlib.contextmanager
def browser_page(url: str, width: int = 1400, height: int = 900) -> Iterator:
    """A Playwright page on `url`, connected to the viser server (Connecting... gone)."""
    from playwright.sync_api import sync_playwright

    # Playwright launches with a fresh temporary profile of its own (no --user-data-dir).
    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=CHROMIUM, headless=True, args=FLAGS)
        try:
            page = browser.new_page(viewport={"width": width, "height": height})
            page.set_default_timeout(120_000)  # software WebGL on 2 shared cores is slow
            page.goto(url)
            wait_connected(page)
            yield page
        finally:
            browser.close()


@contextlib.contextmanager
def browser_pages(url: str, n: int, width: int = 1100, height: int = 800) -> Iterator[list]:
    """`n` pages of one Chromium, each in its own context: `n` separate viser clients."""
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=CHROMIUM, headless=True, args=FLAGS)
        try:
            pages = []
            for _ in range(n):
                page = browser.new_context(viewport={"width": width, "height": height}).new_page()
                page.set_default_timeout(120_000)
                page.goto(url)
                wait_connected(page)
                pages.append(page)
            yield pages
        finally:
            browser.close()


def wait_connected(page, timeout_ms: int = 60_000) -> None:
    page.wait_for_function(
        "() => window.__viserSceneTree !== undefined && "
        "!document.body.innerText.includes('Connecting')",
        timeout=timeout_ms,
    )


def scene_node_names(page) -> list[str]:
    return page.evaluate(
        "() => { const s = window.__viserSceneTree.getState();"
        " return Object.keys(s.nodeFromName ?? s); }"
    )


def node_world_position(page, name: str) -> list[float] | None:
    """World position of a scene node's three.js object, or None if it is not mounted yet."""
    return page.evaluate(
        """(name) => {
            const obj = window.__viserMutable?.nodeRefFromName?.[name];
            if (!obj) return null;
            obj.updateWorldMatrix(true, false);
            const e = obj.matrixWorld.elements;
            return [e[12], e[13], e[14]];
        }""",
        name,
    )


def close_notifications(page) -> None:
    """Close notices such as 'Software WebGL rendering detected' before a screenshot."""
    page.evaluate(
        """() => {
            for (const el of document.querySelectorAll('[class*="Notification"] button')) {
                el.click();
            }
        }"""
    )


def gui_input(page, label: str):
    """The input of the viser GUI control labelled `label` (its <label> is not linked by id)."""
    label_el = page.locator("label").filter(has_text=label).first
    row = label_el.locator("xpath=ancestor::div[contains(@class, 'mantine-Flex-root')][1]")
    return row.locator("input").first


def node_visible(page, name: str) -> bool:
    """Whether a scene node is mounted and visible in the browser."""
    return bool(
        page.evaluate(
            "(name) => { const o = window.__viserMutable?.nodeRefFromName?.[name];"
            " return !!o && o.visible; }",
            name,
        )
    )


def project_to_screen(page, xyz) -> tuple[float, float] | None:
    """Page pixel coordinates of the world point `xyz` [m] through the client's three.js camera
    (None before the canvas exists)."""
    return page.evaluate(
        """(p) => {
            const m = window.__viserMutable;
            const canvas = m?.canvas, cam = m?.camera, root = m?.nodeRefFromName?.[''];
            if (!canvas || !cam || !root) return null;
            cam.updateMatrixWorld();
            const v = root.position.clone().set(p[0], p[1], p[2]).project(cam);  // NDC
            const r = canvas.getBoundingClientRect();
            return [r.left + (v.x + 1) / 2 * r.width, r.top + (1 - v.y) / 2 * r.height];
        }""",
        list(map(float, xyz)),
    )


def mesh_centers(page, name: str) -> list[list[float]]:
    """World centres [m] of the bounding boxes of every mesh under the scene node `name` (e.g.
    the handles of a transform gizmo), visible or not."""
    return page.evaluate(
        """(name) => {
            const obj = window.__viserMutable?.nodeRefFromName?.[name];
            if (!obj) return [];
            obj.updateWorldMatrix(true, true);
            const out = [];
            obj.traverse((c) => {
                if (!c.isMesh || !c.geometry) return;
                c.geometry.computeBoundingBox();
                const v = c.geometry.boundingBox.getCenter(c.position.clone());
                v.applyMatrix4(c.matrixWorld);
                out.push([v.x, v.y, v.z]);
            });
            return out;
        }""",
        name,
    )


def gui_slider(page, label: str):
    """The slider thumb of the viser GUI slider labelled `label`."""
    label_el = page.locator("label").filter(has_text=label).first
    row = label_el.locator("xpath=ancestor::div[contains(@class, 'mantine-Flex-root')][1]")
    return row.get_by_role("slider").first


def wait_until(predicate, timeout_s: float, what: str):
    """Poll `predicate()` every 0.2 s until it returns something truthy (returned), or fail
    saying `what` did not happen within `timeout_s` [s]."""
    import time

    end = time.time() + timeout_s
    while time.time() < end:
        value = predicate()
        if value:
            return value
        time.sleep(0.2)
    raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")
