"""A student's path in a real browser (`make test-browser`): JupyterLab on localhost, a student
notebook opened and run in headless Chromium, its ✗ lines, one solution typed into a cell turning
that exercise ✓, and the Rerun viewer drawn inside the last cell (its canvas not blank).

The browser is the system's Chromium (Debian: `apt-get install chromium`; another one through the
environment variable CHROMIUM), driven by Playwright: Playwright's own browser download needs the
internet, which a classroom or CI machine may not have. Without Chromium the test is skipped and
says why in pytest's summary (`-rs`). The screenshots go to VOXFORMER_EDU_SCREENSHOTS when it is
set (otherwise into the test's temporary folder), to look at what a student sees.
"""

from __future__ import annotations

import importlib.util
import os
import re
import shutil
import socket
import subprocess
import sys
import tempfile
import time
import urllib.request
from contextlib import contextmanager
from io import BytesIO
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parent.parent
NOTEBOOK = "03_query_proposal.ipynb"  # a short student notebook with three exercises and the viewer
# Headless, and quiet on a closed network: without the background-networking flags Chromium keeps
# trying to reach its update and sync servers. SwiftShader draws the viewer's WebGL without a GPU.
CHROMIUM_ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                 "--disable-background-networking", "--disable-component-update", "--disable-sync",
                 "--enable-unsafe-swiftshader"]

pytestmark = pytest.mark.browser


def chromium_path() -> str | None:
    """The Chromium to drive: $CHROMIUM, or chromium / chromium-browser on the PATH."""
    if os.environ.get("CHROMIUM"):
        return os.environ["CHROMIUM"]
    return shutil.which("chromium") or shutil.which("chromium-browser")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@contextmanager
def jupyterlab(root: Path, work: Path, timeout: float = 90.0):
    """A JupyterLab server on localhost serving `root`, with its own config, runtime and
    workspace folders under `work`; yields its base URL and token, and stops it afterwards."""
    port, token = _free_port(), "voxformer-edu-browser-test"
    env = {**os.environ, "OMP_NUM_THREADS": "1", "JUPYTER_CONFIG_DIR": str(work / "config"),
           "JUPYTER_RUNTIME_DIR": str(work / "runtime"), "JUPYTERLAB_WORKSPACES_DIR": str(work / "workspaces"),
           "JUPYTERLAB_SETTINGS_DIR": str(work / "settings"), "IPYTHONDIR": str(work / "ipython")}
    news = work / "settings" / "@jupyterlab" / "apputils-extension" / "notification.jupyterlab-settings"
    news.parent.mkdir(parents=True, exist_ok=True)
    news.write_text('{"fetchNews": "false"}')  # no "official Jupyter news?" question over the notebook
    log = open(work / "jupyterlab.log", "w")
    server = subprocess.Popen(
        [sys.executable, "-m", "jupyterlab", "--no-browser", "--ServerApp.ip=127.0.0.1", f"--ServerApp.port={port}",
         "--ServerApp.port_retries=0", f"--IdentityProvider.token={token}", f"--ServerApp.root_dir={root}",
         "--LabApp.news_url=", "--LabApp.check_for_updates_class=jupyterlab.NeverCheckForUpdate"]
        + (["--allow-root"] if hasattr(os, "geteuid") and os.geteuid() == 0 else []),  # CI runs as root
        env=env, stdout=log, stderr=subprocess.STDOUT)
    url = f"http://127.0.0.1:{port}"
    try:
        deadline = time.monotonic() + timeout
        while True:
            try:
                with urllib.request.urlopen(f"{url}/api/status?token={token}", timeout=5) as r:
                    if r.status == 200:
                        break
            except OSError:
                pass
            if server.poll() is not None or time.monotonic() > deadline:
                tail = (work / "jupyterlab.log").read_text()[-3000:]
                raise RuntimeError(f"JupyterLab did not start; its log:\n{tail}")
            time.sleep(0.5)
        yield url, token
    finally:
        server.terminate()  # the server shuts its kernels down on SIGTERM
        try:
            server.wait(30)
        except subprocess.TimeoutExpired:
            server.kill()
            server.wait()
        log.close()


@contextmanager
def browser_page(executable: str, profile: Path):
    """A page of a fresh headless Chromium profile (Playwright's sync API)."""
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        context = p.chromium.launch_persistent_context(str(profile), executable_path=executable, headless=True,
                                                       args=CHROMIUM_ARGS, viewport={"width": 1400, "height": 1000})
        context.set_default_timeout(120_000)  # a click waits for the page; on a loaded machine, long
        try:
            yield context.pages[0] if context.pages else context.new_page()
        finally:
            context.close()


def wait_ran(page, timeout_s: float, cell=None, before: str | None = None) -> None:
    """Wait until the kernel is idle and every code cell (or `cell`, whose prompt was `before`)
    has run: its prompt holds a number, not [ ] or [*]."""
    prompts = cell.locator(".jp-InputPrompt") if cell is not None else page.locator(".jp-CodeCell .jp-InputPrompt")
    deadline = time.monotonic() + timeout_s
    while True:
        texts = prompts.all_text_contents()
        status = page.locator(".jp-Notebook-ExecutionIndicator").first.get_attribute("data-status")
        if status == "idle" and texts and all(re.search(r"\[\d+\]", t) for t in texts) and texts != [before]:
            return
        if time.monotonic() > deadline:
            raise TimeoutError(f"the cells did not finish in {timeout_s} s (kernel {status}, prompts {texts})")
        time.sleep(1)


def open_notebook(page, url: str, timeout_s: float) -> None:
    """Open a notebook and wait until every code cell shows its prompt and its kernel is
    started and idle. The status bar says so ("Python 3 (ipykernel) | Idle"); the toolbar's
    execution indicator does not: it reads idle while the status bar still says "No Kernel |
    Initializing", and Run All in that state clears the cells' prompts and runs nothing."""
    page.goto(url)
    page.wait_for_function(
        "() => { const p = [...document.querySelectorAll('.jp-CodeCell .jp-InputPrompt')];"
        " return p.length > 0 && p.every(e => e.textContent.includes('[')); }", timeout=timeout_s * 1000)
    page.wait_for_function(
        "() => [...document.querySelectorAll('.jp-StatusBar-Widget')].some("
        "e => /\\| Idle/.test(e.textContent) && !/No Kernel/.test(e.textContent))", timeout=timeout_s * 1000)
    page.locator(".jp-Cell").first.click()  # the notebook has the focus: its commands apply


def until_started(act, started, start_s: float, failure: str, on_miss=None) -> None:
    """Call `act` until `started()` holds within `start_s` of it, three times at most (calling
    `on_miss` after each miss); then AssertionError(failure)."""
    for _ in range(3):
        act()
        deadline = time.monotonic() + start_s
        while not started() and time.monotonic() < deadline:
            time.sleep(1)
        if started():
            return
        if on_miss is not None:
            on_miss()
    raise AssertionError(failure)


def run_all_cells(page, timeout_s: float, start_s: float = 30.0) -> None:
    """Run > Run All Cells, then wait until every cell ran. A cell must start (its prompt [*]
    or a number) within `start_s`; otherwise the click is tried again, twice at most, then it fails."""
    prompts = page.locator(".jp-CodeCell .jp-InputPrompt")

    def started() -> bool:
        return any(re.search(r"\[(\*|\d+)\]", t) for t in prompts.all_text_contents())

    def run_all() -> None:
        page.locator(".lm-MenuBar-itemLabel", has_text="Run").first.click()
        page.locator('li[data-command="runmenu:run-all"]').click()

    until_started(run_all, started, start_s, f"three clicks of Run All started no cell within {start_s} s each",
                  on_miss=lambda: page.keyboard.press("Escape"))  # a dialog the kernel's state may have opened
    wait_ran(page, timeout_s)


def output_text(page) -> str:
    return "\n".join(page.locator(".jp-OutputArea-output").all_text_contents())


def type_solution(page, marker: str, solution: str, timeout_s: float) -> str:
    """Replace the stub line of the cell whose code contains `marker` by `solution`, as a
    student types it, run the cell (Shift+Enter) and return the cell's output text. The
    notebook may still move its focus after Run All (to the last cell, command mode): typing
    is tried again until the editor holds exactly the new text, three times at most."""
    from playwright.sync_api import TimeoutError as PlaywrightTimeout

    sources = page.locator(".jp-CodeCell .cm-content").all_inner_texts()
    index = next(i for i, text in enumerate(sources) if marker in text)
    cell = page.locator(".jp-CodeCell").nth(index)  # by position: its text is about to change
    editor = cell.locator(".cm-content")
    before = cell.locator(".jp-InputPrompt").text_content()
    stub = editor.inner_text()
    typed = stub.replace("# YOUR CODE HERE", solution)
    for _ in range(3):
        editor.click()
        try:
            cell.locator(".cm-editor.cm-focused").wait_for(timeout=10_000)  # edit mode
            page.keyboard.press("Control+a")  # the editor's text
            page.keyboard.insert_text(typed)  # no auto-closed brackets
            page.wait_for_function("([e, s]) => e.innerText.trim() === s.trim()",
                                   arg=[editor.element_handle(), typed], timeout=10_000)
            break
        except PlaywrightTimeout:
            page.keyboard.press("Escape")
            if editor.inner_text().strip() != stub.strip():  # typed into the cell, but not all of it
                raise
    else:
        raise AssertionError(f"three tries could not type into the cell of {marker!r}: it did not keep the focus")
    def run_cell() -> None:
        # The focus may move on after the typing too (the notebook activates its last cell): Shift+Enter
        # must reach this cell's editor, and the cell must start (its prompt [*] or a new number).
        if not cell.locator(".cm-editor.cm-focused").count():
            editor.click()
            cell.locator(".cm-editor.cm-focused").wait_for(timeout=10_000)
        page.keyboard.press("Shift+Enter")

    prompt = cell.locator(".jp-InputPrompt")
    until_started(run_cell, lambda: prompt.text_content() != before, 30,
                  f"three presses of Shift+Enter did not run the cell of {marker!r}")
    wait_ran(page, timeout_s, cell, before)
    return "\n".join(cell.locator(".jp-OutputArea-output").all_text_contents())


def colours_of(png: bytes) -> int:
    """How many distinct colours a screenshot holds (a blank or loading canvas has a handful)."""
    import matplotlib.image

    rgb = (matplotlib.image.imread(BytesIO(png), format="png")[..., :3] * 255).astype(np.uint8)
    return len(np.unique(rgb.reshape(-1, 3), axis=0))


def viewer_screenshot(page, shots: Path, name: str, timeout_s: float, min_colours: int = 200) -> int:
    """Scroll to the Rerun viewer of the last cell, wait until its canvas draws a scene, save
    the canvas and the page; return the canvas's number of colours."""
    canvas = page.locator(".jp-OutputArea-output canvas").last
    canvas.wait_for(state="attached", timeout=timeout_s * 1000)

    def shot() -> bytes:  # the page's pixels where the canvas is (the viewer redraws: it is never "stable")
        canvas.evaluate("c => c.scrollIntoView({block: 'center'})")
        return page.screenshot(clip=canvas.bounding_box())

    deadline, colours = time.monotonic() + timeout_s, 0
    while time.monotonic() < deadline:
        time.sleep(5)
        png = shot()
        colours = colours_of(png)
        if colours >= min_colours:
            time.sleep(5)  # let the viewer finish loading the recording
            png = shot()
            colours = colours_of(png)
            break
    (shots / f"{name}_viewer.png").write_bytes(png)
    page.screenshot(path=str(shots / f"{name}_page.png"))
    return colours


def student_notebooks(out: Path) -> Path:
    spec = importlib.util.spec_from_file_location("make_student", ROOT / "scripts" / "make_student.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    module.make_student(ROOT / "notebooks", out)
    return out


@pytest.fixture(scope="module")
def browser():
    pytest.importorskip("playwright", reason="the browser test needs playwright (the browser extra)")
    executable = chromium_path()
    if executable is None:
        pytest.skip("no Chromium: install it (Debian: apt-get install chromium) or point CHROMIUM at one")
    if not os.access(executable, os.X_OK):
        pytest.skip(f"CHROMIUM={executable} is no executable file")
    return executable


def test_student_runs_notebook_03_in_a_browser(browser, tmp_path):
    shots = Path(os.environ.get("VOXFORMER_EDU_SCREENSHOTS") or tmp_path / "screenshots")
    shots.mkdir(parents=True, exist_ok=True)
    student = student_notebooks(tmp_path / "student")
    profile = Path(tempfile.mkdtemp(dir=tmp_path))  # a fresh Chromium profile
    with jupyterlab(student, tmp_path) as (url, token), browser_page(browser, profile) as page:
        try:
            open_notebook(page, f"{url}/lab/tree/{NOTEBOOK}?token={token}", 120)
            run_all_cells(page, 300)
            text = output_text(page)
            for name in ("3.1", "3.2", "3.3"):
                assert f"✗ Exercise {name}" in text, f"no ✗ line for {name}:\n{text[-3000:]}"
            assert "✓" not in text and "Traceback" not in text, text[-3000:]

            solved = type_solution(page, "mask_tokens_frame5 = None", "mask_tokens_frame5 = Nq - int(occ.count[1])", 120)
            assert "✓ Exercise 3.3: right." in solved, solved

            colours = viewer_screenshot(page, shots, NOTEBOOK[:2], 180)
            assert colours >= 200, f"the viewer's canvas holds {colours} colours: blank or still loading ({shots})"
        except Exception:
            page.screenshot(path=str(shots / f"{NOTEBOOK[:2]}_failed_page.png"))  # what the page showed
            raise
