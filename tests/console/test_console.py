"""The operator console end to end, in a real headless Chromium, against a real `salat serve`.

Separate processes on 127.0.0.1: the skill server (a TP-GMM copy of the shipped `docker`
skill, which it trains at start), `salat console` as a Zenoh client of it, and
`salat teleop-sim` streaming a demonstration; the browser is Debian's Chromium driven by
Playwright. The tests run in file order on one server: train (version 2), stream (one
stored demonstration), delete it, then the playground and its 3D view. Each page's
screenshot goes to a temporary folder, or to `$SALAT_SCREENSHOTS` where set:
`make screenshots` renews docs/img/console-*.png that way, so that a test run leaves the
checkout as it found it.
"""

from __future__ import annotations

import os
import re
import subprocess
import sys
import time
import urllib.error
import urllib.request
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from xml.etree import ElementTree

import pytest
from helpers.server import CLI, start_server, stop
from helpers.service import free_port

from salat_service.cli import main
from salat_service.kinematics.robot import load_robot

CHROMIUM = Path("/usr/bin/chromium")
ARGS = [
    "--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
    "--disable-component-update", "--no-first-run",
]  # fmt: skip
SHIPPED = Path(__file__).resolve().parents[2] / "skills" / "docker" / "skill.toml"
WAIT = 60_000  # [ms] for page conditions: generous, the machine may be busy
PASSWORD = "console-test-password"

pytestmark = pytest.mark.skipif(
    not CHROMIUM.exists(),
    reason="needs Debian's chromium at /usr/bin/chromium (.ci/run installs it)",
)


@dataclass
class Cell:
    endpoint: str
    url: str  # the console on 127.0.0.1
    skills: Path
    server: subprocess.Popen
    console: subprocess.Popen
    login_url: str  # a second console, on 127.0.0.2 with a password
    login_console: subprocess.Popen


def write_tpgmm_docker(skills: Path) -> None:
    """The shipped docker skill with a TP-GMM model and no retraining by policy."""
    # The shipped settings are SALaT's: TP-GMM keeps only the seed.
    model = '[model]\nkind = "tpgmm"\n\n[model.settings]\nseed = 0\n\n'
    text, n = re.subn(
        r"\[model\]\n.*?(?=^\[training\])", model, SHIPPED.read_text(), flags=re.S | re.M
    )
    assert n == 1
    text = text.replace("[training]\n", "[training]\nretrain_every = 1000\n", 1)
    (skills / "docker").mkdir(parents=True)
    (skills / "docker" / "skill.toml").write_text(text)


def start_console(endpoint: str, listen: str, *extra: str) -> subprocess.Popen:
    cmd = [sys.executable, "-c", CLI, "console", "--connect", endpoint, "--listen", listen]
    return subprocess.Popen(
        [*cmd, *extra], stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True
    )


def wait_http(url: str, proc: subprocess.Popen, timeout: float = 60.0) -> None:
    """Until the console answers (any HTTP status), or fail with its output."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise AssertionError(f"the console exited:\n{stop(proc)}")
        try:
            urllib.request.urlopen(url, timeout=2).close()
            return
        except urllib.error.HTTPError:
            return
        except OSError:
            time.sleep(0.1)
    raise AssertionError(f"the console did not answer at {url}:\n{stop(proc)}")


@pytest.fixture(scope="module")
def cell(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Cell]:
    root = tmp_path_factory.mktemp("console")
    write_tpgmm_docker(root / "skills")
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    # The server trains version 1 at start while the console comes up and waits for it.
    server = start_server(root / "skills", root / "data", endpoint)
    url = f"http://127.0.0.1:{free_port()}/"
    console = start_console(endpoint, url[7:-1])
    (root / "password").write_text(PASSWORD + "\n")
    login_url = f"http://127.0.0.2:{free_port()}/"
    login_console = start_console(
        endpoint, login_url[7:-1], "--password-file", str(root / "password")
    )
    try:
        wait_http(url + "api/state", console)
        wait_http(login_url + "api/state", login_console)
        yield Cell(endpoint, url, root / "skills", server, console, login_url, login_console)
    finally:
        out = stop(console)
        if login_console.poll() is None:
            stop(login_console)
        stop(server)
    assert "salat console on " + url + "  no login (this machine only)" in out


@pytest.fixture(scope="module")
def browser() -> Iterator[object]:
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        chromium = p.chromium.launch(executable_path=str(CHROMIUM), args=ARGS)
        yield chromium
        chromium.close()


@pytest.fixture
def page(browser: object) -> Iterator[object]:
    viewport = {"width": 1400, "height": 1250}  # the playground and its 3D view fit in
    context = browser.new_context(viewport=viewport)  # type: ignore[attr-defined]
    page = context.new_page()
    errors: list[str] = []
    page.on("pageerror", lambda e: errors.append(str(e)))
    page.set_default_timeout(WAIT)
    yield page
    context.close()
    assert errors == [], errors  # no script error on any page


@pytest.fixture(scope="module")
def shots(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Where the pages' screenshots go: `$SALAT_SCREENSHOTS`, else a temporary folder."""
    where = os.environ.get("SALAT_SCREENSHOTS")
    if not where:
        return tmp_path_factory.mktemp("screenshots")
    Path(where).mkdir(parents=True, exist_ok=True)
    return Path(where)


def shot(page: object, shots: Path, name: str) -> None:
    # The viewport only: a full-page shot resizes the page and redraws the 3D view.
    path = shots / f"console-{name}.png"
    page.screenshot(path=str(path))  # type: ignore[attr-defined]
    assert path.read_bytes().startswith(b"\x89PNG"), path


def confirm(page: object) -> None:
    page.wait_for_selector("dialog#confirm[open]")  # type: ignore[attr-defined]
    page.click("#confirm-ok")  # type: ignore[attr-defined]


# ---------------------------------------------------------------------------- skills
def test_the_skills_page_lists_the_skill_with_its_state_and_version(cell: Cell, page) -> None:
    page.goto(cell.url)
    page.wait_for_selector("article.skill[data-skill=docker]")
    # Trained at the server's start: the page follows the run and then shows version 1.
    card = page.wait_for_selector(
        "article.skill[data-skill=docker][data-state=ready]", timeout=120_000
    )
    assert card.get_attribute("data-version") == "1"
    assert card.query_selector(".state").inner_text() == "ready"
    rows = card.query_selector_all("table.history tbody tr")
    assert [r.get_attribute("data-version") for r in rows] == ["1"]
    assert rows[0].query_selector(".status").inner_text() == "current"
    page.wait_for_selector("#link-status[data-state=live]")  # the event stream is open


def test_train_shows_the_progress_moving_and_then_the_new_version(
    cell: Cell, page, shots: Path
) -> None:
    page.goto(cell.url)
    card = "article.skill[data-skill=docker]"
    page.wait_for_selector(f"{card}[data-state=ready]")
    page.wait_for_selector("#link-status[data-state=live]")
    page.click(f"{card} button.train")
    confirm(page)
    page.wait_for_selector(f"{card} table.history tr[data-version='2']", timeout=120_000)
    log = page.evaluate("window.salatConsole.progressLog")
    steps = [(e["stage"], e["step"]) for e in log if e["state"] == "training" and e["step"]]
    assert len(set(steps)) >= 2, log  # the bar moved while the server trained
    assert any(e["fraction"] > 0 for e in log if e["state"] == "training"), log
    status = page.inner_text(f"{card} table.history tr[data-version='2'] .status")
    assert status == "current" or status.startswith("kept aside: "), status
    assert page.get_attribute(card, "data-version") == ("2" if status == "current" else "1")
    shot(page, shots, "skills")


# ---------------------------------------------------------------------------- capture, demos
def test_a_teleop_session_appears_live_then_in_the_demonstrations_table(
    cell: Cell, page, shots: Path
) -> None:
    page.goto(cell.url + "#capture")
    page.wait_for_selector("#link-status[data-state=live]")
    sim = [sys.executable, "-c", CLI, "teleop-sim", "docker", "--connect", cell.endpoint]
    sim += ["--skills-dir", str(cell.skills), "--rate", "40", "--duration", "2"]
    sim += ["--operator", "alice"]
    proc = subprocess.Popen(sim, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        row = page.wait_for_selector("#capture-open tr[data-session^='sim-']")
        session = row.get_attribute("data-session")
        first = int(row.query_selector("td.samples").inner_text())
        page.wait_for_function(
            """([s, n]) => {
                const r = document.querySelector(`#capture-open tr[data-session='${s}']`);
                return r && Number(r.querySelector('td.samples').textContent) > n;
            }""",
            arg=[session, first],
        )  # the counts move while the station streams
        assert "alice" in page.inner_text(f"#capture-open tr[data-session='{session}']")
        shot(page, shots, "capture")
        outcome = page.wait_for_selector(f"#capture-outcomes tr[data-session='{session}']")
        assert outcome.get_attribute("data-status") == "accepted"
        assert page.query_selector(f"#capture-open tr[data-session='{session}']") is None
        out, _ = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0 and f"{session}  accepted demo 1" in out, out

    page.goto(cell.url + "#demos")
    row = page.wait_for_selector(f"#demos-table tr[data-session='{session}']")
    text = row.inner_text()
    assert "alice" in text and "accepted" in text and "teleop-sim" not in text
    assert row.get_attribute("data-demo-id") == "1"
    # The plot: one polyline per stored demonstration, over the docker scene of its frames.
    assert page.locator("#demos-plot polyline.demo").count() == 1
    assert page.locator("#demos-plot .shape").count() >= 2
    assert page.locator("#demos-plot g.frame").count() == 2
    shot(page, shots, "demos")


def test_deleting_a_demonstration_asks_first(cell: Cell, page) -> None:
    page.goto(cell.url + "#demos")
    row = page.wait_for_selector("#demos-table tr[data-demo-id='1']")
    row.query_selector("input[type=checkbox]").check()
    page.click("#demos-delete")
    page.wait_for_selector("dialog#confirm[open]")
    assert "ids 1" in page.inner_text("#confirm-text")
    page.click("#confirm-cancel")
    page.wait_for_timeout(300)
    assert page.query_selector("#demos-table tr[data-demo-id='1']") is not None  # kept
    page.click("#demos-delete")
    confirm(page)
    page.wait_for_selector("#demos-table tr[data-demo-id='1']", state="detached")
    assert "no stored demonstrations" in page.inner_text("#demos-table")
    assert page.locator("#demos-plot polyline.demo").count() == 0


# ---------------------------------------------------------------------------- playground
def _answers(page) -> int:
    return int(page.get_attribute("#view-playground", "data-answers"))


def test_the_playground_answers_a_query_and_draws_it(cell: Cell, page, shots: Path) -> None:
    page.goto(cell.url + "#playground")
    page.wait_for_function("Number(document.getElementById('view-playground').dataset.answers) > 0")
    path = page.locator("#pg-scene polyline.trajectory")
    assert path.get_attribute("data-points") == "30"
    before = path.get_attribute("points").split()
    assert len(before) == 30
    assert page.locator("#pg-scene .shape.obstacle").count() == 2  # the two dockers
    assert page.locator("#pg-scene g.frame").count() == 2
    result = page.inner_text("#pg-result")
    assert re.search(r"v2 \(tpgmm\)", result) and re.search(r"[\d.]+ ms on the server", result)
    # Drag the goal docker: a new answer whose path ends at the goal's new place.
    handle = page.locator("#pg-scene g.frame[data-frame=goal] circle.handle").bounding_box()
    x, y = handle["x"] + handle["width"] / 2, handle["y"] + handle["height"] / 2
    n = _answers(page)
    page.mouse.move(x, y)
    page.mouse.down()
    page.mouse.move(x - 60, y + 40, steps=5)
    page.mouse.up()
    page.wait_for_function(
        f"Number(document.getElementById('view-playground').dataset.answers) > {n}"
    )
    page.wait_for_function("!window.salatConsole.views.playground.inFlight")
    goal_x = float(page.input_value("input[name='goal.x']"))
    assert goal_x < 12.5 - 0.5  # dragged to the left
    after = page.locator("#pg-scene polyline.trajectory").get_attribute("points").split()
    end = [float(v) for v in after[-1].split(",")]
    assert abs(end[0] - goal_x) < 2.0 and after[-1] != before[-1]
    shot(page, shots, "playground")


def test_the_robot_follows_the_joint_trajectory_in_3d(cell: Cell, page, shots: Path) -> None:
    meshes: list[str] = []
    page.on(
        "response",
        lambda r: meshes.append(r.url) if "/robots/panda/meshes/" in r.url and r.ok else None,
    )
    page.goto(cell.url + "#playground")
    page.wait_for_function("Number(document.getElementById('view-playground').dataset.answers) > 0")
    page.select_option("#pg-robot", "panda")
    view = "#robot-view"
    expected = len(ElementTree.parse(load_robot("panda").urdf).findall("link/visual/geometry/mesh"))
    page.wait_for_function(
        f"Number(document.querySelector('{view}').dataset.meshesLoaded) === {expected}",
        timeout=120_000,
    )
    assert expected == 11 and len(set(meshes)) == expected
    assert page.get_attribute(view, "data-meshes") == str(expected)
    assert "IK ok" in page.inner_text("#pg-result")
    start = page.get_attribute(view, "data-last-mesh")
    assert page.get_attribute(view, "data-frame") == "0"
    page.click("#robot-play")
    page.wait_for_function(f"Number(document.querySelector('{view}').dataset.frame) >= 3")
    assert page.get_attribute(view, "data-playing") == "true"
    assert page.get_attribute(view, "data-last-mesh") != start  # the hand moved
    assert int(page.input_value("#robot-scrub")) >= 3
    page.click("#robot-play")  # pause
    page.fill("#robot-scrub", "0")
    page.dispatch_event("#robot-scrub", "input")
    page.wait_for_function(f"document.querySelector('{view}').dataset.frame === '0'")
    assert page.get_attribute(view, "data-last-mesh") == start
    shot(page, shots, "robot")


# ---------------------------------------------------------------------------- login
def test_any_address_but_127_0_0_1_requires_a_login(
    cell: Cell,
    page,
    shots: Path,
    capsys: pytest.CaptureFixture,
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    listen = f"127.0.0.2:{free_port()}"
    monkeypatch.delenv("SALAT_CONSOLE_PASSWORD", raising=False)
    assert main(["console", "--listen", listen, "--connect", cell.endpoint]) == 2
    refusal = capsys.readouterr().err
    assert "127.0.0.2, not on 127.0.0.1" in refusal and "needs a login" in refusal
    assert "--password-file" in refusal

    url = cell.login_url
    try:
        with pytest.raises(urllib.error.HTTPError) as denied:
            urllib.request.urlopen(url + "api/skills", timeout=5)
        assert denied.value.code == 401
        bearer = urllib.request.Request(url + "api/skills")
        bearer.add_header("Authorization", f"Bearer {PASSWORD}")
        with urllib.request.urlopen(bearer, timeout=10) as answer:
            assert b'"docker"' in answer.read()
        page.goto(url)
        assert page.url == url + "login"
        page.fill("#password", "wrong-password")
        page.click("button[type=submit]")
        page.wait_for_selector("#login-error:not([hidden])")
        shot(page, shots, "login")
        page.fill("#password", PASSWORD)
        page.click("button[type=submit]")
        page.wait_for_selector("article.skill[data-skill=docker]")
        assert page.url == url
    finally:
        out = stop(cell.login_console)
    assert f"salat console on {url}  login required (password from " in out
