"""The notebooks as a person uses them (issue 37): JupyterLab in a real browser, driven by clicks and keys.

Every other notebook test executes notebooks headless (papermill, nbclient). This module starts
JupyterLab from the venv on 127.0.0.1 with a token, on the quick-scale cache, opens it in Debian's
Chromium (headless, through Playwright) and does what the README tells a person to do:

* **tweak by hand**: open ``notebooks/04_model_comparison.ipynb``, type ``overrides =
  {"windows.width": 7, "experiments.whole_grid_first": False}`` into its parameters cell (Table 2
  at W = 7, and, as the notebook says, only Table 2's runs trained), *Run > Run All Cells*, and
  read Table 2 in the page ("window-7") and the output folder (``out/quick-<params hash>/``, never
  ``figures/``); the run store then holds Table 2's runs at W = 7 and no other section's;
* **label by hand**: open ``notebooks/label_boundaries.ipynb`` on a copy of a quick surrogate clip,
  scrub (drag the slider, type a frame, step buttons), press sub-action buttons, save, and check the
  saved file with the loader (``rugbot.recordings.labels``). Labelling out of order (the second
  segment first, frames before it unlabelled) and saving shows the tool's one-line refusal in the
  page. Then ``rugbot prelabel`` a second clip, open its pre-labels, move one boundary, confirm the
  rest, save, and read the review file back.

Screenshots of each go to a temporary folder, or to ``$RUGBOT_SCREENSHOTS`` when it is set
(``docs/labelling_tool.png`` is the labelling one). Nothing of our code is mocked: the page talks to
a real kernel running the real notebooks.

**Enabling it.** It needs Chromium (``make chromium``: Debian's ``chromium`` package; or
``RUGBOT_CHROMIUM=/path/to/chromium``) and the ``playwright`` package (in ``environment.lock``, so
``make setup`` installs it; no browser is downloaded). Without them the browser tests are skipped
with a line saying so, unless ``RUGBOT_REQUIRE_BROWSER=1`` (``.ci/run`` sets it): then they fail.
The two harness tests at the end (a server that never answers, one that exits) need no browser.

Only loopback is used: the server listens on 127.0.0.1, the browser resolves no other host, and the
tests check that every request the page made went to the server. The fixtures stop the server
(``/api/shutdown``, then signals, then every process it started) and the browser themselves, each
bounded in time; a server that does not answer within ``LAB_START_TIMEOUT_S`` fails the test with
its last log lines.
"""
from __future__ import annotations

import ast
import contextlib
import hashlib
import json
import os
import re
import secrets
import shutil
import signal
import socket
import subprocess
import sys
import time
import urllib.request
from pathlib import Path
from types import SimpleNamespace

import pytest

from rugbot.params import REPO_ROOT

pytestmark = pytest.mark.browser

LAB_START_TIMEOUT_S = 60          # JupyterLab answers in ~3 s here; a cold disk may take longer
RUN_ALL_TIMEOUT_S = 420           # notebook 04 at W = 7 trains Table 2's runs: ~15 s on 2 idle cores
REQUIRE_ENV = "RUGBOT_REQUIRE_BROWSER"
CHROMIUM_FLAGS = ["--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run", "--disable-background-networking",
                  "--disable-component-update", "--disable-sync", "--disable-dev-shm-usage",
                  "--host-resolver-rules=MAP * ~NOTFOUND , EXCLUDE 127.0.0.1"]   # no host but loopback resolves
ENABLE = ("enable it with `make chromium` (Debian's chromium package) or RUGBOT_CHROMIUM=/path/to/chromium, "
          "and `make setup` (installs playwright from environment.lock)")


# ---------------------------------------------------------------------------------------------
# JupyterLab: started from the venv on 127.0.0.1, stopped with everything it started
# ---------------------------------------------------------------------------------------------
class LabError(RuntimeError):
    """The server did not come up; the message ends with its last log lines."""


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


# urllib without proxies: the environment's http_proxy must never see a request to the test server
_LOCAL = urllib.request.build_opener(urllib.request.ProxyHandler({}))


class JupyterLab:
    """One JupyterLab server on 127.0.0.1 serving ``root``, with its own config, data, runtime,
    settings and workspace folders under ``home`` (a person's ~/.jupyter is neither read nor written)."""

    def __init__(self, root: Path, home: Path, env: dict[str, str], port: int | None = None,
                 timeout: float = LAB_START_TIMEOUT_S, cmd: list[str] | None = None):
        self.root, self.home, self.timeout = Path(root), Path(home), timeout
        self.port, self.token = port or _free_port(), secrets.token_hex(16)
        self.url = f"http://127.0.0.1:{self.port}"
        self.log = self.home / "jupyterlab.log"
        dirs = {k: self.home / v for k, v in (("JUPYTER_CONFIG_DIR", "config"), ("JUPYTER_DATA_DIR", "data"),
                                               ("JUPYTER_RUNTIME_DIR", "runtime"), ("JUPYTERLAB_SETTINGS_DIR", "settings"),
                                               ("JUPYTERLAB_WORKSPACES_DIR", "workspaces"))}
        for d in dirs.values():
            d.mkdir(parents=True, exist_ok=True)
        # nothing that reaches outside: no news, no update check, no extension manager index;
        # language servers and terminals are not needed here
        (dirs["JUPYTER_CONFIG_DIR"] / "jupyter_server_config.json").write_text(json.dumps({
            "ServerApp": {"jpserver_extensions": {"jupyter_lsp": False, "jupyter_server_terminals": False}},
            "LabApp": {"news_url": None, "check_for_updates_class": "jupyterlab.NeverCheckForUpdate",
                       "extension_manager": "readonly"}}))
        news = dirs["JUPYTERLAB_SETTINGS_DIR"] / "@jupyterlab" / "apputils-extension"
        news.mkdir(parents=True, exist_ok=True)
        (news / "notification.jupyterlab-settings").write_text(json.dumps({"fetchNews": "false", "checkForUpdates": False}))
        self.env = {**env, **{k: str(v) for k, v in dirs.items()}}
        self.cmd = cmd or [sys.executable, "-m", "jupyterlab", "--no-browser", "--allow-root",
                           "--ServerApp.ip=127.0.0.1", f"--ServerApp.port={self.port}", "--ServerApp.port_retries=0",
                           f"--IdentityProvider.token={self.token}", f"--ServerApp.root_dir={self.root}"]
        self.proc: subprocess.Popen | None = None

    def tail(self, n: int = 25) -> str:
        try:
            lines = self.log.read_text(errors="replace").splitlines()
        except OSError:
            lines = []
        return "\n".join(lines[-n:]) or "(the log is empty)"

    def api(self, path: str, method: str = "GET", timeout: float = 5):
        req = urllib.request.Request(f"{self.url}{path}", method=method,
                                     headers={"Authorization": f"token {self.token}"})
        with _LOCAL.open(req, timeout=timeout) as r:
            body = r.read()
        return json.loads(body) if body.strip() else None

    def start(self) -> "JupyterLab":
        with open(self.log, "wb") as log:
            self.proc = subprocess.Popen(self.cmd, cwd=self.root, env=self.env, stdin=subprocess.DEVNULL, stdout=log,
                                         stderr=subprocess.STDOUT, start_new_session=True)
        deadline = time.monotonic() + self.timeout
        while True:
            rc = self.proc.poll()
            if rc is not None:
                raise LabError(f"JupyterLab exited with status {rc} before it answered on {self.url}; "
                               f"its last log lines:\n{self.tail()}")
            try:
                self.api("/api/status", timeout=2)
                return self
            except (OSError, ValueError):
                pass
            if time.monotonic() > deadline:
                tail = self.tail()
                self.stop()
                raise LabError(f"JupyterLab did not answer on {self.url} within {self.timeout:g} s; "
                               f"its last log lines:\n{tail}")
            time.sleep(0.2)

    def stop(self, grace: float = 20) -> None:
        """Shut the server down through its API (it shuts its kernels down), then signal it, then
        end whatever it started that is still running (kernels run in sessions of their own)."""
        if self.proc is None or self.proc.poll() is not None:
            return
        import psutil
        try:
            started = psutil.Process(self.proc.pid).children(recursive=True)
        except psutil.Error:
            started = []
        try:
            self.api("/api/shutdown", method="POST")
            asked = True
        except (OSError, ValueError):                          # not answering: no grace to wait for
            asked = False
        try:
            self.proc.wait(grace if asked else 0.5)
        except subprocess.TimeoutExpired:
            for sig, wait in ((signal.SIGTERM, 5), (signal.SIGKILL, 5)):
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(self.proc.pid, sig)
                try:
                    self.proc.wait(wait)
                    break
                except subprocess.TimeoutExpired:
                    continue
        _, alive = psutil.wait_procs(started, timeout=5)
        for p in alive:
            with contextlib.suppress(psutil.Error):
                p.kill()
        psutil.wait_procs(alive, timeout=5)


# ---------------------------------------------------------------------------------------------
# the browser
# ---------------------------------------------------------------------------------------------
def _chromium() -> str | None:
    c = os.environ.get("RUGBOT_CHROMIUM") or shutil.which("chromium") or shutil.which("chromium-browser")
    return c if c and os.access(c, os.X_OK) else None


def _need_browser():
    """(sync_playwright, chromium path), or skip -- or fail where RUGBOT_REQUIRE_BROWSER is set (CI)."""
    missing = []
    chromium = _chromium()
    if chromium is None:
        given = os.environ.get("RUGBOT_CHROMIUM")
        missing.append(f"RUGBOT_CHROMIUM={given} is not an executable" if given else
                       "Chromium not found (no chromium or chromium-browser on PATH)")
    try:
        from playwright.sync_api import sync_playwright
    except ImportError:
        sync_playwright = None
        missing.append("the playwright package is not installed")
    if missing:
        msg = "browser test: " + "; ".join(missing)
        if os.environ.get(REQUIRE_ENV, "").strip() not in ("", "0"):
            pytest.fail(f"{msg}, and {REQUIRE_ENV} is set (CI must run the browser test): {ENABLE}", pytrace=False)
        pytest.skip(f"{msg}; {ENABLE}")
    return sync_playwright, chromium


@pytest.fixture(scope="module")
def lab(quick_cache, tmp_path_factory):
    """JupyterLab on copies of the two notebooks, its kernels reading the session's quick cache and
    writing where a person's would (``RUGBOT_OUT`` unset: ``out/<run name>/`` of the repository)."""
    _need_browser()
    from rugbot import data, params
    env = {k: v for k, v in os.environ.items() if k != "RUGBOT_OUT"}
    env["RUGBOT_CACHE"] = str(quick_cache)
    # the quick data, made here if this session has not made it yet (the notebooks only read it)
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("RUGBOT_CACHE", str(quick_cache))
        data.frame_table(params.load("quick"), progress=False)
    root = tmp_path_factory.mktemp("lab-root")
    for nb in ("04_model_comparison.ipynb", "label_boundaries.ipynb"):
        shutil.copyfile(REPO_ROOT / "notebooks" / nb, root / nb)
    server = JupyterLab(root, tmp_path_factory.mktemp("lab-home"), env)
    try:
        server.start()
    except LabError as e:
        pytest.fail(str(e), pytrace=False)
    try:
        yield server
    finally:
        server.stop()


REQUESTS: list[str] = []


@pytest.fixture(scope="module")
def browser(lab, tmp_path_factory):
    """A headless Chromium with a fresh profile; every request its pages make is kept in REQUESTS."""
    import psutil
    sync_playwright, chromium = _need_browser()
    profile = tmp_path_factory.mktemp("chromium-profile")
    before = {p.pid for p in psutil.Process().children(recursive=True)}
    pw = sync_playwright().start()
    ctx = None
    try:
        ctx = pw.chromium.launch_persistent_context(str(profile), executable_path=chromium, headless=True,
                                                    args=CHROMIUM_FLAGS, viewport={"width": 1400, "height": 1000},
                                                    timeout=60_000)
        ctx.set_default_timeout(30_000)
        REQUESTS.clear()
        ctx.on("request", lambda r: REQUESTS.append(r.url))
        yield ctx
    finally:
        with contextlib.suppress(Exception):
            if ctx is not None:
                ctx.close()
        with contextlib.suppress(Exception):
            pw.stop()
        # anything of the browser's still running (it never should be): ended by pid
        left = [p for p in psutil.Process().children(recursive=True) if p.pid not in before]
        for p in left:
            with contextlib.suppress(psutil.Error):
                if str(profile) in " ".join(p.cmdline()) or "playwright" in " ".join(p.cmdline()):
                    p.kill()


@pytest.fixture(scope="module")
def shots(tmp_path_factory):
    d = Path(os.environ["RUGBOT_SCREENSHOTS"]) if os.environ.get("RUGBOT_SCREENSHOTS") else tmp_path_factory.mktemp("shots")
    d.mkdir(parents=True, exist_ok=True)
    return d


# ---------------------------------------------------------------------------------------------
# what a person does in JupyterLab
# ---------------------------------------------------------------------------------------------
def open_notebook(ctx, lab: JupyterLab, name: str, viewport=(1400, 1000)):
    """A new tab on the notebook; returns (page, the notebook panel) once its kernel is idle."""
    page = ctx.new_page()
    page.set_viewport_size({"width": viewport[0], "height": viewport[1]})
    # a workspace of its own, so the tabs of another test are not restored beside it
    page.goto(f"{lab.url}/lab/workspaces/{Path(name).stem}/tree/{name}?token={lab.token}", timeout=60_000)
    panel = page.locator(".jp-NotebookPanel:visible")
    panel.locator(".jp-CodeCell").first.wait_for(timeout=60_000)
    page.locator("#jp-main-statusbar", has_text="Idle").wait_for(timeout=60_000)
    return page, panel


def close_notebook(page, lab: JupyterLab, name: str) -> None:
    """Close the tab and shut its kernel down (its memory is not needed by the next test)."""
    page.close()
    for sess in lab.api("/api/sessions") or []:
        if sess.get("path") == name:
            lab.api(f"/api/sessions/{sess['id']}", method="DELETE")


def type_into_cell(page, panel, index: int, text: str) -> str:
    """Click into code cell ``index``, select its text, type ``text`` key by key; the cell's text after."""
    editor = panel.locator(".jp-CodeCell").nth(index).locator(".cm-content")
    editor.click()
    page.keyboard.press("Control+a")
    page.keyboard.type(text)
    page.keyboard.press("Escape")                            # command mode, as before running
    return "\n".join(editor.locator(".cm-line").all_text_contents())


def prompts(panel) -> list[str]:
    return [p.strip() for p in panel.locator(".jp-CodeCell .jp-InputPrompt").all_text_contents()]


def start_run_all(page, panel) -> int:
    """*Run > Run All Cells* from the menu bar; returns the highest prompt number before."""
    before = _last_count(panel)
    page.locator(".lm-MenuBar-itemLabel", has_text=re.compile(r"^Run$")).click()
    page.locator(".lm-Menu-itemLabel", has_text=re.compile(r"^Run All Cells$")).click()
    return before


def wait_run_all(page, panel, before: int, timeout_s: float) -> None:
    """Until no cell is queued or running any more: every cell has run, or one failed and the rest
    were not run (:func:`ran_clean` tells which)."""
    page.wait_for_function("""([panel, before]) => {
        const ps = [...panel.querySelectorAll('.jp-CodeCell .jp-InputPrompt')].map(p => p.textContent.trim());
        const first = parseInt(((ps[0] || '').match(/\\d+/) || ['0'])[0]);
        return ps.length > 0 && !ps.some(p => p.includes('*')) && first > before;
    }""", arg=[panel.element_handle(), before], timeout=timeout_s * 1000, polling=250)
    page.locator("#jp-main-statusbar", has_text="Idle").wait_for(timeout=30_000)


def run_all(page, panel, timeout_s: float) -> int:
    """Run All Cells and wait for it; returns the highest prompt number before (for :func:`ran_clean`)."""
    before = start_run_all(page, panel)
    wait_run_all(page, panel, before, timeout_s)
    return before


def _last_count(panel) -> int:
    return max([int(n) for p in prompts(panel) for n in re.findall(r"\d+", p)] or [0])


def saved_notebook(path: Path, counts: list, timeout_s: float = 30) -> dict:
    """The notebook as saved with the page's execution ``counts``. Jupyter Server writes a notebook in
    place (its "atomic" writing only keeps a backup), and the tab can read clean before the save
    that Ctrl+S asked for has landed (an autosave left it clean): so a read may find the file
    empty, half written or an earlier save. Read until it parses and holds those counts."""
    deadline, got = time.monotonic() + timeout_s, "(never read)"
    while True:
        try:
            nb = json.loads(path.read_text())
            got = [c.get("execution_count") for c in nb["cells"] if c["cell_type"] == "code"]
            if got == counts:
                return nb
        except (OSError, ValueError, KeyError, TypeError) as e:
            got = f"{type(e).__name__}: {e}"
        if time.monotonic() > deadline:
            raise AssertionError(f"{path}: not saved with the page's execution counts {counts} within "
                                 f"{timeout_s:.0f} s; the file has {got}")
        time.sleep(0.2)


def ran_clean(page, panel, lab: "JupyterLab", name: str, before: int = 0) -> None:
    """Every code cell ran (a prompt number above ``before``), and none has an error output: the page
    shows an error and a warning alike (stderr), so save the notebook (Ctrl+S) and read it."""
    counts = [int(m.group(1)) if (m := re.fullmatch(r"\[(\d+)\]:", p)) else None for p in prompts(panel)]
    page.keyboard.press("Control+s")
    page.locator("#jp-main-dock-panel .lm-TabBar-tab.jp-mod-current:not(.jp-mod-dirty)").wait_for(timeout=30_000)
    nb = saved_notebook(lab.root / name, counts)
    errors = [f"cell [{c.get('execution_count')}]: {o.get('ename')}: {o.get('evalue')}"
              for c in nb["cells"] if c["cell_type"] == "code" for o in c.get("outputs", []) if o.get("output_type") == "error"]
    assert not errors, errors
    assert all(n is not None and n > before for n in counts), f"not every cell ran: {prompts(panel)}"


def notebook_text(panel) -> str:
    return panel.locator(".jp-Notebook").text_content()


def _only_loopback(ctx, lab):
    far = [u for u in REQUESTS if not u.startswith((lab.url + "/", "data:", "blob:", "about:"))]
    assert not far, f"the page made requests beyond the test server: {far[:5]}"


def _sha(folder: Path) -> dict[str, str]:
    return {p.relative_to(folder).as_posix(): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(folder.rglob("*")) if p.is_file()} if folder.is_dir() else {}


# ---------------------------------------------------------------------------------------------
# label by hand
# ---------------------------------------------------------------------------------------------
class Tool:
    """The labelling widget in the page, used through its controls only."""

    def __init__(self, page, panel):
        self.page = page
        self.w = panel.locator(".jp-OutputArea .widget-vbox").first
        self.w.wait_for(timeout=60_000)
        self.n = int(float(self.w.locator(".noUi-handle").get_attribute("aria-valuemax"))) + 1

    def frame(self) -> int:
        return int(self.w.locator(".widget-readout").text_content().strip())

    def status(self) -> str:
        return self.w.locator(".widget-html-content").text_content()

    def listing(self) -> str:
        return self.w.locator("textarea").input_value()

    def image(self) -> str:
        return self.w.locator("img.widget-image").get_attribute("src")

    def _settled(self, frame: int, image_before: str | None = None):
        self.page.wait_for_function("([el, f]) => el.textContent.trim() === String(f)",
                                    arg=[self.w.locator(".widget-readout").element_handle(), frame])
        if image_before is not None:                         # the kernel drew the new frame
            self.page.wait_for_function("([el, src]) => el.getAttribute('src') !== src",
                                        arg=[self.w.locator("img.widget-image").element_handle(), image_before])

    def shot(self, path: Path):
        """A picture of the tool alone, scrolled whole into the notebook's view (nothing drawn over it)."""
        self.w.evaluate("e => e.scrollIntoView({block: 'center'})")
        self.w.screenshot(path=str(path))

    def button(self, name: str):
        return self.w.get_by_role("button", name=name, exact=True)

    def drag_to(self, frame: int):
        """Drag the slider's handle to about ``frame`` (a few frames off at this slider's scale)."""
        base, handle = self.w.locator(".noUi-base").bounding_box(), self.w.locator(".noUi-handle").bounding_box()
        x = base["x"] + base["width"] * frame / (self.n - 1)
        img = self.image()
        self.page.mouse.move(handle["x"] + handle["width"] / 2, handle["y"] + handle["height"] / 2)
        self.page.mouse.down()
        self.page.mouse.move(x, handle["y"] + handle["height"] / 2, steps=6)
        self.page.mouse.up()
        self.page.wait_for_function("([el, src]) => el.getAttribute('src') !== src",
                                    arg=[self.w.locator("img.widget-image").element_handle(), img])

    def type_frame(self, frame: int):
        """Type a frame number into the slider's readout."""
        img, cur = self.image(), self.frame()
        self.w.locator(".widget-readout").click()
        self.page.keyboard.press("Control+a")
        self.page.keyboard.type(str(frame))
        self.page.keyboard.press("Enter")
        self._settled(frame, img if frame != cur else None)

    def scrub_to(self, frame: int):
        """As a person: drag near a far frame, then the -10 / -1 / +1 / +10 buttons to the exact one."""
        if abs(frame - self.frame()) > 15:
            self.drag_to(frame)
        while (cur := self.frame()) != frame:
            d = frame - cur
            step = "+10" if d >= 10 else "-10" if d <= -10 else "+1" if d > 0 else "-1"
            img = self.image()
            self.button(step).click()
            self._settled(cur + int(step), img)

    def press(self, name: str, expect_listing: str | None = None, expect_status: str | None = None):
        """Press a button and wait for the kernel's answer in the listing or the status line."""
        listing, status = self.listing(), self.status()
        self.button(name).click()
        if expect_listing is not None:
            self.page.wait_for_function("([el, s]) => el.value.includes(s)",
                                        arg=[self.w.locator("textarea").element_handle(), expect_listing])
        elif expect_status is not None:
            self.page.wait_for_function("([el, s]) => el.textContent.includes(s)",
                                        arg=[self.w.locator(".widget-html-content").element_handle(), expect_status])
        else:
            self.page.wait_for_function("([t, l, h, s]) => t.value !== l || h.textContent !== s",
                                        arg=[self.w.locator("textarea").element_handle(), listing,
                                             self.w.locator(".widget-html-content").element_handle(), status])


def _row(start: int, end: int, name: str) -> str:
    return f"{start:5d}..{end:5d}  {name}"


@pytest.mark.usefixtures("tweak")                              # notebook 04 trains in its tab meanwhile
def test_a_person_labels_a_clip_and_reviews_prelabels_in_the_labelling_tool(lab, browser, shots, quick_cache, monkeypatch):
    from rugbot import cli, grid, params, recordings, runs
    from rugbot.data import frame_table
    from rugbot.recordings.labels import fsm_violations, read_boundaries, read_review
    from rugbot.taxonomy import ABBREVS, NAMES, is_allowed

    monkeypatch.setenv("RUGBOT_CACHE", str(quick_cache))
    P = params.load("quick")
    cl = recordings.clips(P, progress=False)
    test = cl[(cl["split"] == "test") & ~cl["excluded"]]
    hand, pre = test.iloc[0], test.iloc[1]
    (lab.root / "clips" / "hand").mkdir(parents=True)
    (lab.root / "clips" / "pre").mkdir(parents=True)
    shutil.copyfile(hand["video"], lab.root / "clips" / "hand" / "mine.mp4")
    shutil.copyfile(pre["video"], lab.root / "clips" / "pre" / "theirs.mp4")
    shutil.copyfile(pre["calibration"], lab.root / "clips" / "pre" / "calibration.json")
    truth = read_boundaries(hand["labels"])                  # what the person sees in the video
    label = {i: f"{ABBREVS[i]} {NAMES[i]}" for i in range(len(NAMES))}

    t0 = time.time()
    page, panel = open_notebook(browser, lab, "label_boundaries.ipynb", viewport=(1200, 1500))   # the whole tool in view
    type_into_cell(page, panel, 0, 'profile = "quick"\nvideo = "clips/hand/mine.mp4"\nlabels_path = None')
    ran_clean(page, panel, lab, "label_boundaries.ipynb", run_all(page, panel, 120))
    tool = Tool(page, panel)
    assert tool.status() == "new labels" and tool.listing() == "(no boundaries)"
    assert tool.n == int(truth[-1][1]) + 1

    # the wrong order: the second segment's boundary before frame 0 has a label; save is refused in one line
    s1, _, l1 = truth[1]
    tool.type_frame(s1)
    tool.press(label[l1], expect_listing=NAMES[l1])
    tool.press("save", expect_status="not saved")
    refusal = tool.status()
    assert refusal == f"clips/hand/mine.labels.csv: not saved: frames 0..{s1 - 1} have no label (mark frame 0)", refusal
    assert "\n" not in refusal and not (lab.root / "clips" / "hand" / "mine.labels.csv").exists()
    assert tool.w.locator(".widget-html-content b").count() == 1           # shown in bold, as the tool writes it
    tool.shot(shots / "labelling_refusal.png")

    # then every boundary as it is in the video, scrubbing to each
    tool.scrub_to(0)
    tool.press(label[truth[0][2]], expect_listing=_row(0, s1 - 1, NAMES[truth[0][2]]))
    for s, e, lab_id in truth[2:]:
        tool.scrub_to(s)
        tool.press(label[lab_id], expect_listing=f"{s:5d}..")
    tool.press("save", expect_status="saved ")
    assert tool.status() == "saved clips/hand/mine.labels.csv", tool.status()
    saved = lab.root / "clips" / "hand" / "mine.labels.csv"
    assert read_boundaries(saved, n_frames=tool.n, clip="mine", fsm="refuse") == truth     # the loader's checks
    tool.shot(shots / "labelling_by_hand.png")

    # an order the knot FSM forbids is saved (a person labels what happened), with a one-line warning in the page
    s2, _, l2 = truth[2]
    wrong = next(b for b in range(len(NAMES)) if b not in (l1, l2) and not is_allowed(l1, b))
    tool.scrub_to(s2)
    tool.press(label[wrong])
    tool.press("save", expect_status="warning")
    warned = fsm_violations([r if i != 2 else (r[0], r[1], wrong) for i, r in enumerate(truth)])
    assert warned[0] == f"rows 2-3: {NAMES[l1]} then {NAMES[wrong]} is not a transition of the FSM (Figure 3; frame {s2})"
    assert tool.status() == "saved clips/hand/mine.labels.csv" + "".join(f"; warning: {w}" for w in warned), tool.status()
    assert tool.w.locator(".widget-html-content b").count() == len(warned)
    tool.press(label[l2])                                            # put right again
    tool.press("save")
    assert tool.status() == "saved clips/hand/mine.labels.csv", tool.status()
    assert read_boundaries(saved, n_frames=tool.n, clip="mine", fsm="refuse") == truth
    hand_s = time.time() - t0

    # pre-labels from the quick profile's windowed LogReg (section 04's; stored by the quick paper run,
    # trained here if this session has not run it), as `rugbot prelabel` is run on a folder of clips
    ft = frame_table(P, progress=False)
    grid.execute([runs.make_spec(P, ft, "logreg_window", "mixed")], ft, P, progress=False)
    t1 = time.time()
    assert cli.main(["prelabel", str(lab.root / "clips" / "pre"), "--params", "quick",
                     "--model", "logreg_window/mixed/full/seed0"]) == 0
    prelabels = read_boundaries(lab.root / "clips" / "pre" / "theirs.labels.csv")
    assert len(prelabels) >= 3, prelabels

    type_into_cell(page, panel, 0, 'profile = "quick"\nvideo = "clips/pre/theirs.mp4"\nlabels_path = None')
    ran_clean(page, panel, lab, "label_boundaries.ipynb", run_all(page, panel, 120))
    tool = Tool(page, panel)
    starts = [s for s, _, _ in prelabels]
    assert tool.status() == (f"loaded clips/pre/theirs.labels.csv: 0 of {len(starts)} boundaries confirmed "
                             f"(pre-labels by logreg_window/mixed/full/seed0)"), tool.status()
    assert tool.listing().count("? pre-label, not confirmed") == len(starts), tool.listing()
    # correct one boundary: move the second pre-label boundary 2 frames (to where the person sees it)
    i = 1
    k, lab_k = starts[i], prelabels[i][2]
    new = k - 2 if k - 2 > starts[i - 1] else k + 2
    assert new not in starts and (i + 1 == len(starts) or new < starts[i + 1])
    tool.scrub_to(k)
    tool.press("remove boundary")
    assert f"{k:5d}.." not in tool.listing()
    tool.scrub_to(new)
    tool.press(label[lab_k], expect_listing=f"{new:5d}..")
    # confirm the others, one by one (the picture half way: some confirmed, some not)
    others = [s for s in starts if s != k]
    for j, s in enumerate(others, 1):
        tool.scrub_to(s)
        tool.press("confirm boundary", expect_status=f"confirmed the boundary at frame {s}:")
        if j == len(others) // 2:
            assert "? pre-label, not confirmed" in tool.listing()
            tool.shot(shots / "labelling_tool.png")
    assert "? pre-label" not in tool.listing(), tool.listing()
    assert tool.status().endswith(f"{len(starts)} of {len(starts)} boundaries confirmed (pre-labels by logreg_window/mixed/full/seed0)")
    tool.press("save", expect_status="saved ")
    assert tool.status() == "saved clips/pre/theirs.labels.csv", tool.status()
    path = lab.root / "clips" / "pre" / "theirs.labels.csv"
    rows = read_boundaries(path, n_frames=tool.n, clip="theirs")
    assert [s for s, _, _ in rows] == sorted(set(starts) - {k} | {new})
    assert dict((s, l) for s, _, l in rows)[new] == lab_k
    assert read_review(path, "theirs") == ("logreg_window/mixed/full/seed0", {s for s, _, _ in rows})   # all confirmed
    print(f"\nlabelling tool in the browser: by hand {hand_s:.1f} s ({len(truth)} boundaries), "
          f"pre-label review {time.time() - t1:.1f} s ({len(starts)} boundaries)")
    close_notebook(page, lab, "label_boundaries.ipynb")
    _only_loopback(browser, lab)


# ---------------------------------------------------------------------------------------------
# tweak by hand
# ---------------------------------------------------------------------------------------------
NB04 = "04_model_comparison.ipynb"
TWEAK = 'profile = "quick"\noverrides = {"windows.width": 7, "experiments.whole_grid_first": False}'
TWEAKED = ast.literal_eval(TWEAK.split("overrides = ", 1)[1])     # what the typed cell means


@pytest.fixture(scope="module")
def tweak(lab, browser):
    """Notebook 04 open, its parameters cell typed in and *Run All Cells* clicked -- then left running:
    Table 2's runs train while the labelling test works in another tab, and the test
    that checks it comes last. So the two cost about the longer one's time, not the sum."""
    from rugbot import params
    tweaked = params.load("quick", overrides=TWEAKED)
    out = REPO_ROOT / "out" / tweaked.run_name                 # where the README says a tweaked run writes
    t = SimpleNamespace(run_name=tweaked.run_name, out=out, existed=out.exists(), figures=_sha(REPO_ROOT / "figures"),
                        t0=time.time(), page=None)
    try:
        t.page, t.panel = open_notebook(browser, lab, NB04)
        t.opened = time.time() - t.t0
        t.text = type_into_cell(t.page, t.panel, 0, TWEAK)
        t.before = start_run_all(t.page, t.panel)
        t.clicked = time.perf_counter()
        yield t
    finally:
        if t.page is not None:
            with contextlib.suppress(Exception):
                close_notebook(t.page, lab, NB04)
        if not t.existed:
            shutil.rmtree(out, ignore_errors=True)             # a person's own folder of this tweak is left as it was


def test_a_person_sets_w7_in_notebook_04_in_jupyterlab_and_gets_table2_at_w7_in_its_own_folder(tweak, lab, browser, shots,
                                                                                               quick_cache, monkeypatch):
    page, panel = tweak.page, tweak.panel
    assert tweak.text == TWEAK, tweak.text                   # the cell holds what was typed, nothing auto-inserted
    wait_run_all(page, panel, tweak.before, RUN_ALL_TIMEOUT_S)
    took = time.perf_counter() - tweak.clicked
    ran_clean(page, panel, lab, NB04, tweak.before)
    shown = notebook_text(panel)
    assert f"profile quick: W = 7 frames; output out/{tweak.run_name}/" in shown, shown[:3000]
    assert "output figures" not in shown
    table2 = panel.locator(".jp-OutputArea-output table", has_text="LogReg (per-frame)")
    assert table2.count() == 1
    assert "LogReg (window-7)" in table2.text_content() and "window-11" not in table2.text_content()
    table2.scroll_into_view_if_needed()
    page.screenshot(path=str(shots / "04_table2_w7.png"))
    panel.locator(".jp-CodeCell").first.scroll_into_view_if_needed()
    page.screenshot(path=str(shots / "04_parameters_w7.png"))          # the edited cell and the output folder line
    # on disk: the override's folder has this run's Table 2, and figures/ is as it was
    md = tweak.out / "table2_models.md"
    assert md.stat().st_mtime >= tweak.t0 and "LogReg (window-7)" in md.read_text()
    assert _sha(REPO_ROOT / "figures") == tweak.figures, "the tweaked run wrote into figures/"
    # experiments.whole_grid_first off: Table 2's runs at W = 7 are in the store, and none that only
    # another section trains at W = 7 (the W-free runs, per-frame LogReg, are the quick run's own)
    from rugbot import data, grid, params, runs
    monkeypatch.setenv("RUGBOT_CACHE", str(quick_cache))
    p7, p11 = params.load("quick", overrides=TWEAKED), params.load("quick")
    ft = data.frame_table(p7, progress=False)
    table2 = {s.key for s in grid.section_specs(p7, ft, "table2").values()} | {runs.make_spec(p7, ft, "transformer", "synthetic_only").key}
    others = {s.key for s in grid.all_specs(p7, ft)} - table2 - {s.key for s in grid.all_specs(p11, ft)}
    assert all(runs.store_path(k).exists() for k in table2)
    assert others and not [k for k in others if runs.store_path(k).exists()], "notebook 04 trained other sections' runs"
    print(f"\nnotebook 04 in the browser: opened in {tweak.opened:.1f} s, Run All Cells took {took:.1f} s "
          f"(beside the labelling test)")
    _only_loopback(browser, lab)


# ---------------------------------------------------------------------------------------------
# the harness itself: a server that does not come up fails with its log, never hangs (no browser needed)
# ---------------------------------------------------------------------------------------------
def test_a_server_that_never_answers_fails_within_its_timeout_with_its_last_log_lines(tmp_path):
    silent = [sys.executable, "-c", "import time; print('starting, but never listening', flush=True); time.sleep(120)"]
    lab = JupyterLab(tmp_path, tmp_path / "home", dict(os.environ), timeout=2, cmd=silent)
    t0 = time.monotonic()
    with pytest.raises(LabError, match=r"did not answer on http://127\.0\.0\.1:\d+ within 2 s") as e:
        lab.start()
    assert time.monotonic() - t0 < 30 and "starting, but never listening" in str(e.value)
    assert lab.proc.poll() is not None                       # stopped, not left running


def test_a_server_that_exits_fails_at_once_with_its_last_log_lines(tmp_path):
    with socket.socket() as busy:                            # the port is taken: JupyterLab gives up
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        lab = JupyterLab(tmp_path, tmp_path / "home", dict(os.environ), port=busy.getsockname()[1], timeout=60)
        t0 = time.monotonic()
        with pytest.raises(LabError, match="exited with status") as e:
            lab.start()
    assert time.monotonic() - t0 < 60 and "already in use" in str(e.value), str(e.value)
