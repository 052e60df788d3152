"""The web page of ``taskkb serve`` in a real browser: headless Chromium driven by Selenium.

One ``taskkb serve`` subprocess (a free port of 127.0.0.1, a token) over a temporary SQLite
knowledge base of the bundled ``corpus/train``, and one Chromium for the module. The page's
answers are checked against the CLI's (``taskkb ... --json`` in a subprocess, on the same
database) and against the API's own JSON. Skipped, saying why, only when Chromium or its
driver is not installed (``bash .ci/chromium.sh`` installs Debian's ``chromium`` and
``chromium-driver``; CI runs it). With ``TASKKB_SCREENSHOT=PATH`` the search page with its
results is saved there (``docs/server-search.png`` is made that way).
"""

from __future__ import annotations

import json
import os
import shutil
import socket
import subprocess
import sys
import time
import urllib.error
import urllib.request
from collections import Counter
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from selenium import webdriver
from selenium.common.exceptions import TimeoutException
from selenium.webdriver.chrome.service import Service
from selenium.webdriver.common.action_chains import ActionChains
from selenium.webdriver.common.by import By
from selenium.webdriver.common.keys import Keys
from selenium.webdriver.remote.webdriver import WebDriver
from selenium.webdriver.remote.webelement import WebElement
from selenium.webdriver.support.ui import WebDriverWait

ROOT = Path(__file__).resolve().parents[1]
TRAIN = ROOT / "corpus" / "train"
QUERY_FILE = ROOT / "corpus" / "test" / "cooking" / "c11_cut_apple.xml"
TOKEN = "browser-test-token"
TEXT = "pick up the cup and pour water"
WAIT = 60  # seconds for a page update (a first query builds the lexical index)


def _find(env: str, names: list[str]) -> str | None:
    given = os.environ.get(env, "").strip()
    if given:
        return given if os.access(given, os.X_OK) else None
    for name in names:
        found = shutil.which(name) or (name if os.access(name, os.X_OK) else None)
        if found:
            return found
    return None


CHROMIUM = _find("TASKKB_CHROMIUM", ["chromium", "/usr/lib/chromium/chromium"])
CHROMEDRIVER = _find("TASKKB_CHROMEDRIVER", ["chromedriver", "/usr/lib/chromium/chromedriver"])

pytestmark = pytest.mark.skipif(
    CHROMIUM is None or CHROMEDRIVER is None,
    reason="Chromium or chromedriver not installed (bash .ci/chromium.sh installs Debian's "
    "chromium and chromium-driver): browser tests skipped",
)



# ---------------------------------------------------------------- the server and the CLI


def _cli(db: Path, *args: str) -> Any:
    """``taskkb --db DB ARGS... --json``, parsed; a failure shows its stderr."""
    proc = subprocess.run(
        [sys.executable, "-m", "taskkb.cli", "--db", str(db), *args, "--json"],
        capture_output=True, text=True, timeout=300, cwd=ROOT, check=False,
    )
    assert proc.returncode == 0, f"taskkb {' '.join(args)} failed: {proc.stderr.strip()[-2000:]}"
    return json.loads(proc.stdout)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _get_json(url: str) -> Any:
    with urllib.request.urlopen(url, timeout=30) as res:
        return json.loads(res.read())


def _get_text(url: str) -> str:
    with urllib.request.urlopen(url, timeout=30) as res:
        return res.read().decode("utf-8")


@pytest.fixture(scope="module")
def kb_path(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A SQLite knowledge base of corpus/train (the 30 training trees)."""
    db = tmp_path_factory.mktemp("browser-kb") / "kb.sqlite"
    out = _cli(db, "ingest", str(TRAIN.relative_to(ROOT)))  # cwd is ROOT: short sources
    assert out["stored"] == 30, out
    return db


@pytest.fixture(scope="module")
def server(kb_path: Path, tmp_path_factory: pytest.TempPathFactory) -> Iterator[str]:
    """A real ``taskkb serve`` subprocess; yields its base URL."""
    port = _free_port()
    log = tmp_path_factory.mktemp("browser-server") / "server.log"
    env = {k: v for k, v in os.environ.items() if k != "TASKKB_TOKEN"}
    with log.open("wb") as out:
        proc = subprocess.Popen(
            [sys.executable, "-m", "taskkb.cli", "--db", str(kb_path), "serve",
             "--host", "127.0.0.1", "--port", str(port), "--token", TOKEN],
            stdout=out, stderr=subprocess.STDOUT, cwd=ROOT, env=env,
        )
    base = f"http://127.0.0.1:{port}"
    try:
        deadline = time.monotonic() + 120
        while True:
            if proc.poll() is not None:
                pytest.fail(f"taskkb serve exited with {proc.returncode}: "
                            f"{log.read_text(errors='replace')[-3000:]}")
            try:
                if _get_json(base + "/api/health").get("status") == "ok":
                    break
            except (urllib.error.URLError, ConnectionError, OSError):
                pass
            if time.monotonic() > deadline:
                pytest.fail(f"taskkb serve did not answer: {log.read_text(errors='replace')}")
            time.sleep(0.2)
        yield base
    finally:
        proc.terminate()
        try:
            proc.wait(timeout=20)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(timeout=20)


@pytest.fixture(scope="module")
def driver() -> Iterator[WebDriver]:
    """Headless Chromium, the system's own driver (Selenium downloads nothing)."""
    os.environ["SE_OFFLINE"] = "true"
    options = webdriver.ChromeOptions()
    options.binary_location = str(CHROMIUM)
    for arg in ("--headless=new", "--no-sandbox", "--disable-gpu", "--disable-dev-shm-usage",
                "--window-size=1280,1000", "--no-first-run", "--disable-extensions"):
        options.add_argument(arg)
    options.set_capability("goog:loggingPrefs", {"browser": "ALL"})
    drv = webdriver.Chrome(service=Service(executable_path=str(CHROMEDRIVER)), options=options)
    try:
        yield drv
    finally:
        drv.quit()


@pytest.fixture()
def page(driver: WebDriver, server: str) -> WebDriver:
    """The page, freshly loaded."""
    driver.get(server + "/")
    _wait(driver, lambda d: "tasks" in d.find_element(By.ID, "health").text)
    return driver


# ---------------------------------------------------------------- page helpers


def _wait(drv: WebDriver, cond: Any, timeout: float = WAIT) -> Any:
    try:
        return WebDriverWait(drv, timeout, poll_frequency=0.1).until(cond)
    except TimeoutException:
        status = drv.find_element(By.ID, "status").text
        pytest.fail(f"the page did not update in {timeout} s (status line: {status!r})")


def _results(drv: WebDriver, caption: str, where: str = "results") -> list[WebElement]:
    """The result rows once the results' caption names the query."""
    box = drv.find_element(By.ID, where)

    def ready(_: WebDriver) -> list[WebElement] | bool:
        if box.get_attribute("aria-busy") == "true":
            return False
        err = box.find_elements(By.CSS_SELECTOR, ".error")
        if err:
            pytest.fail(f"the page shows an error: {err[0].text}")
        caps = box.find_elements(By.CSS_SELECTOR, "caption")
        if caps and caption in caps[0].text:
            return box.find_elements(By.CSS_SELECTOR, "tr.result")
        return False

    return _wait(drv, ready)


def _ids(rows: list[WebElement]) -> list[int]:
    return [int(r.get_attribute("data-id")) for r in rows]


def _scores(rows: list[WebElement]) -> list[str]:
    return [r.find_element(By.CSS_SELECTOR, "td.num").text for r in rows]


def _count_nodes(node: dict[str, Any], kinds: Counter[str]) -> int:
    kinds[node["kind"]] += 1
    return 1 + sum(_count_nodes(c, kinds) for c in node.get("children", []))


def _tree_root(task: dict[str, Any]) -> dict[str, Any]:
    tree = task.get("tree")
    if isinstance(tree, dict):
        return tree.get("root", tree)
    return task["root"]


def _set_k(drv: WebDriver, k: int) -> None:
    box = drv.find_element(By.ID, "k")
    box.clear()
    box.send_keys(str(k))


# ---------------------------------------------------------------- tests


def test_page_loads_offline_assets_only(page: WebDriver, server: str) -> None:
    """The page, its script and style come from the server itself; nothing else is fetched."""
    assert page.title == "taskkb"
    assert page.find_element(By.ID, "health").text.startswith("30 tasks")
    resources = page.execute_script(
        "return performance.getEntriesByType('resource').map(e => e.name)")
    assert any(r.endswith("/static/app.js") for r in resources), resources
    assert any(r.endswith("/static/style.css") for r in resources), resources
    assert all(r.startswith(server + "/") for r in resources), resources
    severe = [e for e in page.get_log("browser") if e["level"] == "SEVERE"]
    assert not severe, severe


def test_text_search_gives_the_cli_answers(page: WebDriver, kb_path: Path) -> None:
    """Enter in the search box: the same ids, in the same order, and scores as the CLI."""
    _set_k(page, 8)
    box = page.find_element(By.ID, "q")
    box.send_keys(TEXT, Keys.ENTER)
    rows = _results(page, TEXT)
    cli = _cli(kb_path, "similar", "--text", TEXT, "-k", "8")
    assert _ids(rows) == [r["id"] for r in cli]
    assert _scores(rows) == [f"{r['score']:.3f}" for r in cli]
    assert "8 answers" in page.find_element(By.ID, "status").text
    path = os.environ.get("TASKKB_SCREENSHOT", "").strip()
    if path:  # docs/server-search.png
        page.execute_script("window.scrollTo(0, 0)")
        assert page.save_screenshot(path)
    # Each answer's link is reachable by Tab from the search box.
    box.click()
    reached = set()
    for _ in range(60):
        ActionChains(page).send_keys(Keys.TAB).perform()
        active = page.switch_to.active_element
        if active.get_attribute("data-task"):
            reached.add(int(active.get_attribute("data-task")))
    assert set(_ids(rows)) <= reached


def test_explain_toggle_shows_why(page: WebDriver, kb_path: Path) -> None:
    """The explain box re-runs the query; each answer shows what the CLI's --explain says."""
    page.find_element(By.ID, "q").send_keys(TEXT, Keys.ENTER)
    _results(page, TEXT)
    page.find_element(By.ID, "explain").click()
    why = _wait(page, lambda d: d.find_elements(By.CSS_SELECTOR, "#results tr.why"))
    cli = _cli(kb_path, "similar", "--text", TEXT, "--explain")
    assert len(why) == len(cli)
    for row, answer in zip(why, cli, strict=True):
        text = row.text
        assert "Signals:" in text
        for term in answer["explain"]["shared_terms"]:
            assert term["term"] in text
        for action in answer["explain"]["shared_actions"]:
            assert action in text


def test_upload_a_tree_file(page: WebDriver, kb_path: Path) -> None:
    """The file picker sends the tree; its nearest tasks are the CLI's for that file."""
    _set_k(page, 10)
    page.find_element(By.ID, "tree-file").send_keys(str(QUERY_FILE))
    rows = _results(page, QUERY_FILE.name)
    cli = _cli(kb_path, "similar", str(QUERY_FILE), "-k", "10")
    assert _ids(rows) == [r["id"] for r in cli]
    assert _scores(rows) == [f"{r['score']:.3f}" for r in cli]


def test_drop_a_tree_file(page: WebDriver, kb_path: Path) -> None:
    """A file dropped on the drop zone (a real drop event) is searched like a chosen one."""
    query = ROOT / "corpus" / "test" / "welding" / "w12_tack_weld_frame.xml"
    page.execute_script(
        """
        const file = new File([arguments[0]], arguments[1], {type: "text/xml"});
        const dt = new DataTransfer();
        dt.items.add(file);
        const zone = document.getElementById("drop");
        for (const type of ["dragenter", "dragover", "drop"]) {
          zone.dispatchEvent(new DragEvent(type, {dataTransfer: dt, bubbles: true,
                                                  cancelable: true}));
        }
        """,
        query.read_text(encoding="utf-8"), query.name)
    rows = _results(page, query.name)
    cli = _cli(kb_path, "similar", str(query), "-k", "10")
    assert _ids(rows) == [r["id"] for r in cli]


def test_task_diagram_matches_the_tree(page: WebDriver, server: str) -> None:
    """A result's link opens the task: one SVG node per tree node, by kind; its source."""
    page.find_element(By.ID, "q").send_keys("weld the seam", Keys.ENTER)
    rows = _results(page, "weld the seam")
    link = rows[0].find_element(By.CSS_SELECTOR, "a[data-task]")
    task_id = int(link.get_attribute("data-task"))
    link.send_keys(Keys.ENTER)  # keyboard activation of the link
    heading = _wait(page, lambda d: d.find_elements(By.ID, "task-title"))[0]
    assert heading.text.startswith(f"Task {task_id}:")
    assert page.switch_to.active_element == heading
    task = _get_json(f"{server}/api/tasks/{task_id}")
    kinds: Counter[str] = Counter()
    expected = _count_nodes(_tree_root(task), kinds)
    nodes = page.find_elements(By.CSS_SELECTOR, "#task-view svg.tree g.node")
    assert len(nodes) == expected
    assert Counter(n.get_attribute("data-kind") for n in nodes) == kinds
    # Laid out tidily: no two nodes overlap.
    boxes = page.execute_script(
        "return [...document.querySelectorAll('#task-view svg.tree g.node')].map(g => {"
        "const b = g.getBBox(); const m = g.transform.baseVal.consolidate().matrix;"
        "return [b.x + m.e, b.y + m.f, b.width, b.height]; })")
    for i, (x1, y1, w1, h1) in enumerate(boxes):
        for x2, y2, w2, h2 in boxes[i + 1:]:
            assert x1 + w1 <= x2 or x2 + w2 <= x1 or y1 + h1 <= y2 or y2 + h2 <= y1
    source = page.find_element(By.CSS_SELECTOR, "#task-view pre.source").text
    assert source.strip() == _get_text(f"{server}/api/tasks/{task_id}/source").strip()


def test_similar_to_a_stored_task(page: WebDriver, kb_path: Path) -> None:
    """A task's "Find similar tasks" button answers as ``taskkb similar --id``."""
    page.get(page.current_url.split("#")[0] + "#task/5")
    _wait(page, lambda d: d.find_elements(By.ID, "task-title"))
    page.find_element(By.XPATH, "//button[text()='Find similar tasks']").click()
    rows = _results(page, "task 5")
    cli = _cli(kb_path, "similar", "--id", "5", "-k", "10")
    assert _ids(rows) == [r["id"] for r in cli]
    assert 5 not in _ids(rows)


def test_diagram_of_a_deeper_tree(page: WebDriver, server: str) -> None:
    """The biggest stored tree: every node drawn, children below their parent."""
    tasks = _get_json(f"{server}/api/tasks?limit=100")["tasks"]
    sizes = {}
    for t in tasks:
        sizes[t["id"]] = _count_nodes(_tree_root(_get_json(f"{server}/api/tasks/{t['id']}")),
                                      Counter())
    biggest = max(sizes, key=lambda i: (sizes[i], -i))
    box = page.find_element(By.ID, "task-id")
    box.send_keys(str(biggest), Keys.ENTER)
    _wait(page, lambda d: d.find_elements(By.ID, "task-title"))
    nodes = page.find_elements(By.CSS_SELECTOR, "#task-view svg.tree g.node")
    assert len(nodes) == sizes[biggest]
    ys = sorted({round(float(n.get_attribute("transform").split(",")[1].rstrip(")")))
                 for n in nodes})
    assert len(ys) >= 3  # the corpus's biggest trees have at least three levels


def test_compare_two_tasks(page: WebDriver, kb_path: Path) -> None:
    """Two tasks side by side with the CLI's angular similarity."""
    page.find_element(By.ID, "cmp-a").send_keys("3")
    page.find_element(By.ID, "cmp-b").send_keys("17", Keys.ENTER)
    sim = _wait(page, lambda d: d.find_elements(By.ID, "cmp-sim"))[0]
    cli = _cli(kb_path, "compare", "id:3", "id:17")
    assert sim.text == f"{cli['angular'][0][1]:.3f}"
    assert len(page.find_elements(By.CSS_SELECTOR, "#compare-view svg.tree")) == 2


def test_transfer_form(page: WebDriver, kb_path: Path) -> None:
    """The transfer form's answers are the CLI's."""
    page.find_element(By.ID, "tr-source").send_keys("1")
    page.find_element(By.ID, "tr-where").send_keys("1")
    page.find_element(By.ID, "tr-new").send_keys("2")
    k = page.find_element(By.ID, "tr-k")
    k.clear()
    k.send_keys("5", Keys.ENTER)
    rows = _results(page, "transferred", where="transfer-view")
    cli = _cli(kb_path, "transfer", "id:1", "--replace", "1", "--with", "id:2", "-k", "5")
    assert _ids(rows) == [a["id"] for a in cli["answers"]]
    assert f"{cli['sim_to_source']:.3f}" in page.find_element(By.ID, "transfer-view").text


def test_map_of_the_knowledge_base(page: WebDriver, server: str) -> None:
    """One point per task, coloured by category; a point opens its task."""
    page.find_element(By.CSS_SELECTOR, "#map-form button").click()
    points = _wait(page, lambda d: d.find_elements(By.CSS_SELECTOR, "#map-view a.pt"))
    api = _get_json(f"{server}/api/map?method=word")["points"]
    assert sorted(int(p.get_attribute("data-task")) for p in points) == sorted(
        p["id"] for p in api)
    colours: dict[str, set[str]] = {}
    by_id = {p["id"]: p["category"] for p in api}
    for p in points:
        fill = p.find_element(By.TAG_NAME, "circle").get_attribute("fill")
        colours.setdefault(by_id[int(p.get_attribute("data-task"))], set()).add(fill)
    assert all(len(c) == 1 for c in colours.values())  # one colour per category
    assert len({next(iter(c)) for c in colours.values()}) == len(colours)  # all different
    target = int(points[0].get_attribute("data-task"))
    points[0].find_element(By.TAG_NAME, "circle").click()
    heading = _wait(page, lambda d: d.find_elements(By.ID, "task-title"))[0]
    assert heading.text.startswith(f"Task {target}:")


def test_a_write_without_the_token_is_refused(page: WebDriver, server: str,
                                              tmp_path: Path) -> None:
    """The ingest form without the token, or with a wrong one, shows the refusal; nothing is
    stored. With the token, the tree is stored (this test runs last: it adds a task)."""
    tree = tmp_path / "browser_new_task.xml"
    tree.write_text(
        '<root BTCPP_format="4"><BehaviorTree ID="BrowserNewTask"><Sequence>'
        '<Action ID="OpenGripper"/><Action ID="WaveHello"/></Sequence></BehaviorTree></root>',
        encoding="utf-8")
    before = _get_json(server + "/api/health")["tasks"]
    view = page.find_element(By.ID, "ingest-view")
    for token in ("", "wrong-token"):
        page.find_element(By.ID, "token").clear()
        if token:
            page.find_element(By.ID, "token").send_keys(token)
        page.find_element(By.ID, "ing-files").send_keys(str(tree))
        page.execute_script("arguments[0].replaceChildren()", view)  # no stale answer
        page.find_element(By.CSS_SELECTOR, "#ingest-form button").click()
        err = _wait(page, lambda d: view.find_elements(By.CSS_SELECTOR, ".error"))[0]
        assert err.get_attribute("data-status") in ("401", "403"), err.text
        assert err.text.startswith(f"Error {err.get_attribute('data-status')}:")
        assert _get_json(server + "/api/health")["tasks"] == before
        page.find_element(By.ID, "ing-files").clear()
    page.find_element(By.ID, "token").clear()
    page.find_element(By.ID, "token").send_keys(TOKEN)
    page.find_element(By.ID, "ing-files").send_keys(str(tree))
    page.find_element(By.CSS_SELECTOR, "#ingest-form button").click()
    ok = _wait(page, lambda d: view.find_elements(By.CSS_SELECTOR, ".ok"))[0]
    assert ok.text.startswith("Added 1,"), ok.text
    assert _get_json(server + "/api/health")["tasks"] == before + 1
