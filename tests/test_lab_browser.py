"""A notebook in a real browser: JupyterLab, headless Chromium, run all cells, move a slider.

nbval checks what a kernel computes; this checks what a reader sees: that the widgets of notebook 01
render in JupyterLab (no "Error displaying widget") and that moving a slider redraws its figure.
Skips, saying why, without Chromium and chromedriver (Debian: ``apt-get install chromium
chromium-driver``), without selenium (the ``dev`` extra) or without the KITTI subset
(``VDEPTH_KITTI_ROOT``). JupyterLab serves a copy of the notebook from a temporary folder, on a free
port of 127.0.0.1 with a token of its own, and is shut down in any case.

"Run All Cells" is done when every prompt in the page is numbered and every code cell of the notebook's
model has an execution count (``window.jupyterapp``, exposed for the test): the closing cell of asserts
is collapsed and shows no prompt in the page, so counting prompts alone never reaches the number of
code cells.
"""
from __future__ import annotations

import os
import re
import secrets
import shutil
import socket
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent
NOTEBOOK = "01_stereo_geometry.ipynb"
# upper bounds, generous for a busy 2-core machine (a quiet one needs a fraction of each)
SERVER_START_S = 120    # JupyterLab answering /api/status
PAGE_LOAD_S = 120       # the notebook panel and its kernel ready
RUN_ALL_S = 480         # every cell executed
REDRAW_S = 60           # the figure redrawn after the slider moved


def _missing() -> str | None:
    for exe in ("chromium", "chromedriver"):
        if shutil.which(exe) is None:
            return f"{exe} is not installed (Debian: apt-get install chromium chromium-driver)"
    try:
        import selenium  # noqa: F401
    except ImportError:
        return "selenium is not installed (pip install -e '.[dev]')"
    root = os.environ.get("VDEPTH_KITTI_ROOT", "")
    if not root or not Path(root).is_dir():
        return f"notebook {NOTEBOOK} needs the KITTI subset: VDEPTH_KITTI_ROOT is not set or not a folder"
    return None


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _wait(what: str, timeout_s: float, check, interval_s: float = 0.5):
    """``check()``'s first truthy value, polled every ``interval_s``; fails naming ``what`` after ``timeout_s``."""
    deadline = time.monotonic() + timeout_s
    while True:
        value = check()
        if value:
            return value
        if time.monotonic() > deadline:
            pytest.fail(f"timed out after {timeout_s:.0f} s waiting for {what}")
        time.sleep(interval_s)


def _server_up(url: str) -> bool:
    try:
        with urllib.request.urlopen(url, timeout=2) as r:
            return r.status == 200
    except OSError:
        return False


@pytest.fixture
def lab(tmp_path):
    """``(base_url, token)`` of a JupyterLab serving a copy of ``notebooks/`` in ``tmp_path``."""
    reason = _missing()
    if reason:
        pytest.skip(reason)
    served = tmp_path / "notebooks"
    served.mkdir()
    shutil.copy(REPO / "notebooks" / NOTEBOOK, served / NOTEBOOK)  # the browser's autosave never touches the checkout
    port, token = _free_port(), secrets.token_hex(16)
    # every cell in the page: JupyterLab's default windowing leaves cells outside the view unrendered,
    # so their prompts could never be read
    settings = tmp_path / "lab-settings" / "@jupyterlab" / "notebook-extension"
    settings.mkdir(parents=True)
    (settings / "tracker.jupyterlab-settings").write_text('{"windowingMode": "none"}\n')
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(REPO), os.environ.get("PYTHONPATH", "")]).rstrip(os.pathsep),
               VDEPTH_FAST="1", JUPYTER_CONFIG_DIR=str(tmp_path / "config"), JUPYTER_RUNTIME_DIR=str(tmp_path / "runtime"),
               JUPYTERLAB_SETTINGS_DIR=str(tmp_path / "lab-settings"))
    env.pop("MPLBACKEND", None)  # the kernel must use the inline backend, not Agg
    log = open(tmp_path / "jupyterlab.log", "w")
    proc = subprocess.Popen(
        [sys.executable, "-m", "jupyterlab", "--no-browser", "--ServerApp.ip=127.0.0.1", f"--ServerApp.port={port}",
         "--ServerApp.port_retries=0", "--allow-root", f"--IdentityProvider.token={token}", f"--ServerApp.root_dir={tmp_path}",
         "--LabApp.news_url=None", "--LabApp.expose_app_in_browser=True", "--LabApp.check_for_updates_class=jupyterlab.NeverCheckForUpdate"],
        stdout=log, stderr=subprocess.STDOUT, env=env, start_new_session=True)
    base = f"http://127.0.0.1:{port}"
    try:
        _wait("JupyterLab to start", SERVER_START_S,
              lambda: proc.poll() is not None or _server_up(f"{base}/api/status?token={token}"))
        if proc.poll() is not None:
            pytest.fail(f"JupyterLab exited with {proc.returncode}: {(tmp_path / 'jupyterlab.log').read_text()[-2000:]}")
        yield base, token
    finally:
        proc.terminate()
        try:
            proc.wait(timeout=15)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(timeout=15)
        log.close()


@pytest.fixture
def browser():
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    options = webdriver.ChromeOptions()
    options.binary_location = shutil.which("chromium")
    for arg in ("--headless=new", "--no-sandbox", "--disable-dev-shm-usage", "--disable-gpu", "--window-size=1400,1000"):
        options.add_argument(arg)
    driver = webdriver.Chrome(service=Service(shutil.which("chromedriver")), options=options)
    driver.set_page_load_timeout(PAGE_LOAD_S)
    try:
        yield driver
    finally:
        driver.quit()


def _figures_of_slider(driver, slider) -> str | None:
    """The ``src`` of every image in the cell that holds ``slider``, joined (None while there is none)."""
    return driver.execute_script(
        "const cell = arguments[0].closest('.jp-Cell');"
        "const srcs = cell ? Array.from(cell.querySelectorAll('.jp-OutputArea img')).map(i => i.src) : [];"
        "return srcs.length ? srcs.join(' ') : null;", slider)


def _static_figure_above(driver, slider) -> str | None:
    """The ``src`` of the images of the nearest cell above ``slider``'s that shows one: the figure drawn once
    at the slider's default (``vdepth.viz.redraw_on_change`` draws nothing until a slider moves)."""
    return driver.execute_script(
        "let cell = arguments[0].closest('.jp-Cell');"
        "while (cell && (cell = cell.previousElementSibling)) {"
        "  const srcs = Array.from(cell.querySelectorAll('.jp-OutputArea img')).map(i => i.src);"
        "  if (srcs.length) return srcs.join(' ');"
        "}"
        "return null;", slider)


def test_notebook_01_runs_and_its_slider_redraws(lab, browser):
    from selenium.webdriver.common.by import By
    from selenium.webdriver.common.keys import Keys

    base, token = lab
    t0 = time.monotonic()
    browser.get(f"{base}/lab/tree/notebooks/{NOTEBOOK}?token={token}")
    _wait("the notebook to open", PAGE_LOAD_S, lambda: browser.find_elements(By.CSS_SELECTOR, ".jp-Notebook .jp-Cell"))
    _wait("the kernel to be idle", PAGE_LOAD_S, lambda: browser.execute_script(
        "const s = document.querySelector('.jp-Notebook'); return s && document.body.innerText.includes('Idle');"))
    run_menu = _wait("the Run menu", PAGE_LOAD_S, lambda: [e for e in browser.find_elements(
        By.CSS_SELECTOR, ".lm-MenuBar-item") if e.text.strip() == "Run"])
    run_menu[0].click()
    run_all = _wait("Run All Cells in the Run menu", 10, lambda: [e for e in browser.find_elements(
        By.CSS_SELECTOR, "li.lm-Menu-item") if e.text.split("\t")[0].split("\n")[0].strip() == "Run All Cells"])
    run_all[0].click()

    n_cells = len(browser.find_elements(By.CSS_SELECTOR, ".jp-Notebook .jp-CodeCell"))

    def prompts():
        return browser.execute_script(
            "return Array.from(document.querySelectorAll('.jp-Notebook .jp-CodeCell .jp-InputArea-prompt'))"
            ".map(p => p.textContent.trim());")

    def error_shown():
        return browser.execute_script(
            "return Array.from(document.querySelectorAll('.jp-OutputArea-output[data-mime-type=\"application/vnd.jupyter.stderr\"]'))"
            ".map(e => e.textContent).filter(t => t.includes('Traceback') || /Error/.test(t.split('\\n')[0]));")

    def execution_counts():  # from the notebook's model: a cell whose input is collapsed shows no prompt in the page
        return browser.execute_script(
            "const nb = window.jupyterapp && window.jupyterapp.shell.currentWidget;"
            "if (!nb || !nb.content || !nb.content.model) return null;"
            "return Array.from(nb.content.model.cells).filter(c => c.type === 'code').map(c => c.executionCount);")

    def all_executed():  # every shown prompt has a number (none queued or running: [*]), every code cell a count, or a cell failed
        p, counts = prompts(), execution_counts()
        return error_shown() or (bool(p) and all(re.fullmatch(r"\[\s*\d+\s*\]:?", x) for x in p)
                                 and counts is not None and len(counts) == n_cells and all(counts))

    try:
        _wait(f"all {n_cells} code cells to run", RUN_ALL_S, all_executed, interval_s=1.0)
    except BaseException:
        print("prompts:", prompts(), "execution counts:", execution_counts())
        raise
    tracebacks = error_shown()
    assert not tracebacks, f"a cell raised: {tracebacks[0][-1500:]}"
    assert "Error displaying widget" not in browser.page_source, "a widget failed to render"

    slider = _wait("a rendered slider", REDRAW_S, lambda: browser.find_elements(By.CSS_SELECTOR, ".widget-slider"))[0]
    before = _wait("the figure drawn above the slider", REDRAW_S, lambda: _static_figure_above(browser, slider))
    assert _figures_of_slider(browser, slider) is None, "the slider's figure is drawn twice before it moves"
    handle = slider.find_element(By.CSS_SELECTOR, ".noUi-handle")
    low, high, now = (float(handle.get_attribute(a)) for a in ("aria-valuemin", "aria-valuemax", "aria-valuenow"))
    target = f"{(now + high) / 2:.1f}" if now < high else f"{(now + low) / 2:.1f}"
    readout = slider.find_element(By.CSS_SELECTOR, ".widget-readout")  # editable: type a value, press Enter
    browser.execute_script("arguments[0].scrollIntoView({block: 'center'});", readout)
    readout.click()
    readout.send_keys(Keys.CONTROL, "a")
    readout.send_keys(target, Keys.ENTER)
    _wait(f"the slider to move from {now:g} to {target}", REDRAW_S,
          lambda: abs(float(handle.get_attribute("aria-valuenow")) - float(target)) < 1e-6 * max(1.0, abs(float(target))) + 0.51)
    after = _wait("the figure to change after the slider moved", REDRAW_S,
                  lambda: (src := _figures_of_slider(browser, slider)) and src != before and src)
    assert after != before
    assert "Error displaying widget" not in browser.page_source, "a widget failed to render after the slider moved"
    print(f"notebook {NOTEBOOK} in JupyterLab + headless Chromium: {time.monotonic() - t0:.0f} s")
