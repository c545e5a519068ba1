"""The dashboard in a real headless browser (Debian's chromium, driven by Playwright).

A real `slamd serve` receives the first 150 scans of the Intel slice over HTTP; the page
at / must list the map, draw the occupancy grid and the trajectory on its canvas (pixels
checked, not just "it ran"), place the trajectory on the grid's free cells (the
world -> pixel transform from map.yaml), show the API's counts, and follow a second
robot live through the event stream without a reload.
"""

from __future__ import annotations

import shutil
from pathlib import Path

import httpx
import pytest
from live_server import running_server

from server.replay import ServiceClient, replay
from slam.io.carmen import read_carmen

SLICE = Path(__file__).parent / "data" / "intel_slice.clf.bz2"
MAP = "intel-slice"
FIRST_SCANS = 150
LIVE_SCANS = 40
TRAJECTORY_RGB = (0x0B, 0x5F, 0xFF)  # TRAJECTORY_COLOURS[0] in server/static/app.js
# Without the background-networking flags Chromium keeps dialling out of a closed network.
CHROMIUM_ARGS = [
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-dev-shm-usage",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
]


def chromium_path() -> str:
    path = shutil.which("chromium") or shutil.which("chromium-browser")
    if path is None:
        pytest.skip("Debian's chromium is not installed (`make setup` installs it)")
    return path


@pytest.fixture(scope="module")
def records():
    return read_carmen(SLICE)


@pytest.fixture(scope="module")
def service(tmp_path_factory, records):
    root = tmp_path_factory.mktemp("dashboard")
    with running_server(root / "data", root / "server.log") as url:
        with ServiceClient(url) as api:
            replay(records[:FIRST_SCANS], api, MAP, "r1", rate=None)
        yield url


@pytest.fixture(scope="module")
def page(service):
    from playwright.sync_api import sync_playwright

    executable = chromium_path()
    with sync_playwright() as pw:
        browser = pw.chromium.launch(executable_path=executable, args=CHROMIUM_ARGS)
        try:
            context = browser.new_context(viewport={"width": 1200, "height": 800})
            page = context.new_page()
            errors: list[str] = []
            page.on("pageerror", lambda exc: errors.append(str(exc)))
            page.goto(f"{service}/")
            page.click(f'#maps button[data-map="{MAP}"]', timeout=15_000)
            page.wait_for_function(
                """(n) => {
                  const s = window.slamd && window.slamd.state;
                  return s && s.drawn && s.drawn.grid && s.drawn.poses >= n &&
                         document.getElementById('count-scans').textContent === String(n);
                }""",
                arg=FIRST_SCANS,
                timeout=20_000,
            )
            page.errors = errors  # type: ignore[attr-defined]
            yield page
        finally:
            browser.close()


def canvas_stats(page) -> dict:
    """Pixel statistics of the canvas as drawn (getImageData, not a screenshot)."""
    return page.evaluate(
        """([tr, tg, tb]) => {
          const c = document.getElementById('canvas');
          const d = c.getContext('2d').getImageData(0, 0, c.width, c.height).data;
          const bg = [205, 205, 205];
          let n = 0, nonBg = 0, trajectory = 0, dark = 0, light = 0, sum = 0, sum2 = 0;
          for (let i = 0; i < d.length; i += 4) {
            const r = d[i], g = d[i + 1], b = d[i + 2];
            n++;
            const y = 0.299 * r + 0.587 * g + 0.114 * b;
            sum += y; sum2 += y * y;
            if (Math.abs(r - bg[0]) + Math.abs(g - bg[1]) + Math.abs(b - bg[2]) > 6) nonBg++;
            const dr = Math.abs(r - tr), dg = Math.abs(g - tg), db = Math.abs(b - tb);
            if (dr < 40 && dg < 40 && db < 40) trajectory++;
            if (r < 60 && g < 60 && b < 60) dark++;
            if (r > 245 && g > 245 && b > 245) light++;
          }
          const mean = sum / n;
          return {n, nonBg, trajectory, dark, light, std: Math.sqrt(sum2 / n - mean * mean)};
        }""",
        list(TRAJECTORY_RGB),
    )


def test_map_is_listed_and_counts_match_the_api(service, page):
    info = httpx.get(f"{service}/maps/{MAP}").json()
    text = {k: page.text_content(f"#count-{k}") for k in ("nodes", "scans", "loops", "edges")}
    assert text == {
        "nodes": str(info["nodes"]),
        "scans": str(FIRST_SCANS),
        "loops": str(info["loop_closures"]),
        "edges": str(info["edges"]),
    }
    assert info["nodes"] > 1
    assert page.text_content("#map-title") == MAP
    assert not page.errors  # no uncaught exception in the page


def test_canvas_shows_grid_and_trajectory(page, tmp_path):
    page.screenshot(path=str(tmp_path / "dashboard.png"))
    s = canvas_stats(page)
    assert s["nonBg"] > 0.05 * s["n"], s  # not blank
    assert s["std"] > 10, s  # not a flat fill
    assert s["dark"] > 100, s  # occupied cells (walls) of the grid
    assert s["light"] > 1000, s  # free cells of the grid
    assert s["trajectory"] > 100, s  # the trajectory's stroke


def test_graph_edges_are_drawn_by_kind(service, page):
    graph = httpx.get(f"{service}/maps/{MAP}/graph").json()
    drawn = page.evaluate("window.slamd.state.drawn.edges")
    for kind in ("odometry", "scan_match", "loop"):
        assert drawn[kind] == sum(e["kind"] == kind for e in graph["edges"]), kind
    assert sum(drawn.values()) == len(graph["edges"]) > 0


def test_trajectory_lies_on_free_cells_of_the_grid(service, page):
    """World -> pixel from map.yaml: each pose, mapped like the trajectory, lands on a
    free (white) grid cell; a flipped axis or a wrong origin would put it on grey."""
    poses = httpx.get(f"{service}/maps/{MAP}/poses").json()["trajectories"][0]["poses"]
    fraction = page.evaluate(
        """(poses) => {
          const st = window.slamd.state;
          const saved = {...st.layers};
          Object.assign(st.layers, {odometry: false, scan_match: false, loop: false,
                                    trajectories: false});
          window.slamd.redraw();
          const c = document.getElementById('canvas');
          const ctx = c.getContext('2d');
          const {scale: s, tx, ty} = st.view;
          let free = 0;
          for (const [x, y] of poses) {
            const px = ctx.getImageData(Math.floor(tx + s * x), Math.floor(ty - s * y), 1, 1).data;
            if (px[0] > 245) free++;
          }
          Object.assign(st.layers, saved);
          window.slamd.redraw();
          return free / poses.length;
        }""",
        poses,
    )
    assert fraction > 0.9


def test_follows_a_second_robot_live(service, page, records):
    assert page.text_content("#status") == "live"  # the event stream is open
    renders = int(page.evaluate("document.body.dataset.renders"))
    events = int(page.evaluate("window.slamd.state.eventsSeen"))
    with ServiceClient(service) as api:
        chunk = records[FIRST_SCANS : FIRST_SCANS + LIVE_SCANS]
        replay(chunk, api, MAP, "r2", rate=None)
    total = FIRST_SCANS + LIVE_SCANS
    # the new scans' events reach the page on the stream, well inside its 15 s safety poll
    page.wait_for_function(
        "(before) => window.slamd.state.eventsSeen > before", arg=events, timeout=10_000
    )
    # ... and it redraws from them (slow on a loaded 2-core machine: no tight bound here)
    page.wait_for_function(
        """(total) => {
          const s = window.slamd.state;
          return document.getElementById('count-scans').textContent === String(total) &&
                 s.poses && s.poses.trajectories.length === 2 &&
                 s.drawn.poses === total;
        }""",
        arg=total,
        timeout=30_000,
    )
    assert int(page.evaluate("document.body.dataset.renders")) > renders
    assert page.locator("#trajectories li").count() == 2


def test_shows_a_3d_map_from_above(service, page):
    """A dimension-3 map: its top-down height image and its trajectory's x, y on the canvas
    (the same world -> pixel transform as a grid's, from map.yaml), then back to 2D."""
    import base64

    import numpy as np

    from slam.sim import simulate_loop

    def b64(a):
        return base64.b64encode(np.ascontiguousarray(a, dtype="<f4").tobytes()).decode()

    clouds = simulate_loop(beams=16, frames=6, columns=360, seed=3, laps=0.06).clouds
    scans = [
        {"seq": k, "stamp": c.stamp, "cloud": {"points": b64(c.points)}}
        for k, c in enumerate(clouds)
    ]
    with httpx.Client(base_url=service, timeout=60.0) as client:
        assert client.post("/maps", json={"name": "city", "dimension": 3}).status_code == 201
        assert client.post("/maps/city/trajectories", json={"robot": "car"}).status_code == 201
        r = client.post("/maps/city/trajectories/0/scans:batch", json={"scans": scans})
        assert r.status_code == 201, r.text
    page.click('#maps button[data-map="city"]', timeout=15_000)
    page.wait_for_function(
        """(n) => {
          const s = window.slamd.state;
          return s.map === 'city' && s.drawn && s.drawn.grid && s.drawn.poses === n;
        }""",
        arg=len(clouds),
        timeout=30_000,
    )
    assert page.text_content("#layer-grid-label") == "top-down map"
    s = canvas_stats(page)
    assert s["nonBg"] > 0.05 * s["n"] and s["std"] > 10, s  # the height image
    assert s["trajectory"] > 20, s
    # the heading drawn is the pose's yaw (3D rows: x y z qx qy qz qw)
    last = httpx.get(f"{service}/maps/city/poses").json()["trajectories"][0]["poses"][-1]
    qx, qy, qz, qw = last[3:]
    yaw = np.arctan2(2 * (qw * qz + qx * qy), 1 - 2 * (qy * qy + qz * qz))
    assert page.evaluate("(p) => window.slamd.heading(p)", last) == pytest.approx(yaw, abs=1e-12)
    page.click(f'#maps button[data-map="{MAP}"]')
    page.wait_for_function(
        "(n) => window.slamd.state.map !== 'city' && window.slamd.state.drawn.poses >= n",
        arg=FIRST_SCANS,
        timeout=20_000,
    )
    assert not page.errors
