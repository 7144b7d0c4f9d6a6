"""The web page in a real browser: Debian's Chromium, driven by Playwright, against the real
daemon over TCP with a token and the mock printer on a pseudo-terminal. Everything is done
through the page alone; the mock's log shows what reached the printer. Each test leaves a
screenshot in its temporary folder.
"""

import os
import shutil
import subprocess
import sys
import time

import pytest
import yaml

from conftest import EXAMPLES
from test_daemon import HOST_COMMANDS, Daemon, free_port, moves, poll, start_mock

CHROMIUM = os.environ.get("ARXELD_CHROMIUM", "/usr/bin/chromium")
TOKEN = "page-test-token-" + "k" * 24


@pytest.fixture(scope="module")
def browser():
    from playwright.sync_api import sync_playwright

    if not os.path.exists(CHROMIUM):
        pytest.fail(f"no Chromium at {CHROMIUM}: `make test` installs Debian's chromium (or set ARXELD_CHROMIUM)")
    with sync_playwright() as p:
        b = p.chromium.launch(executable_path=CHROMIUM, args=[
            "--no-sandbox", "--disable-gpu", "--disable-background-networking", "--disable-component-update",
            "--disable-sync", "--no-first-run"])
        yield b
        b.close()


class Host:
    """The daemon on TCP with a token, and the mock printer behind it."""

    def __init__(self, tmp_path, settings="speedup=20", extra=()):
        self.mock, tty, self.log = start_mock(tmp_path, settings)
        token_file = tmp_path / "token"
        token_file.write_text(TOKEN + "\n")
        token_file.chmod(0o600)
        self.port = free_port()
        self.url = f"http://127.0.0.1:{self.port}/"
        self.daemon = Daemon(tmp_path, tty, ["--listen", f"127.0.0.1:{self.port}", "--token-file", str(token_file),
                                             *extra]).start()

    def job_lines(self):
        return [c for c in self.log.read_text().splitlines() if not c.startswith(HOST_COMMANDS)]

    def close(self):
        self.daemon.stop()
        self.mock.terminate()
        self.mock.wait(timeout=10)


@pytest.fixture
def host(tmp_path):
    made = []

    def make(**kw):
        made.append(Host(tmp_path, **kw))
        return made[-1]

    yield make
    for h in made:
        h.close()


@pytest.fixture
def page(browser, tmp_path, request):
    context = browser.new_context(viewport={"width": 1200, "height": 900})
    pg = context.new_page()
    pg.set_default_timeout(30_000)
    requested, errors = [], []
    pg.on("request", lambda r: requested.append(r.url))
    pg.on("pageerror", lambda e: errors.append(str(e)))  # an uncaught exception in the page's scripts
    pg.requested = requested
    yield pg
    pg.screenshot(path=str(tmp_path / f"{request.node.name}.png"), full_page=True)
    context.close()
    assert errors == []


def log_in(page, host, token=TOKEN):
    page.goto(host.url)
    page.fill("#token", token)
    page.click("#login-form button")


def number(page, selector, attribute=None):
    """A number the page shows, for poll(): its CSP forbids the eval that wait_for_function needs."""
    text = page.get_attribute(selector, attribute) if attribute else page.inner_text(selector)
    return float(text.split()[0])


def wait_job(page, state, job_id=None, timeout_s=30):
    """Wait until the queue shows a job in ``state`` (or ``job_id`` in it); return its id."""
    sel = f'#queue li[data-state="{state}"]' + (f'[data-job="{job_id}"]' if job_id else "")
    page.wait_for_selector(sel, timeout=timeout_s * 1000)
    return int(page.get_attribute(sel, "data-job"))


def test_wrong_token_is_refused_and_the_right_one_never_shows_in_a_url(host, page):
    h = host()
    log_in(page, h, token="not-the-token")
    page.wait_for_selector("#login-error:has-text('Refused')")
    assert "wrong token" in page.inner_text("#login-error") and page.is_hidden("#dashboard")
    log_in(page, h)
    page.wait_for_selector("#dashboard:not([hidden])")
    page.wait_for_selector("#state[data-state='ready']")
    cookie, = page.context.cookies()
    assert cookie["httpOnly"] and cookie["sameSite"] == "Strict" and TOKEN not in cookie["value"]
    assert page.evaluate("document.cookie") == ""  # HttpOnly: the page's scripts cannot read it
    assert page.requested and not [u for u in page.requested if TOKEN in u]
    # The cookie alone makes no change: a foreign page cannot add X-Requested-With.
    status = page.evaluate("""fetch('/printer/cooldown', {method: 'POST', body: '{}'}).then(r => r.status)""")
    assert status == 403
    page.click("#logout")
    page.wait_for_selector("#login:not([hidden])")
    assert page.context.cookies() == []


def test_preheat_while_idle_shows_the_temperatures_change(host, page):
    h = host()
    time.sleep(1.5)  # a sample or two before the page opens: the graph has history from the start
    log_in(page, h)
    page.wait_for_selector("#temp-graph[data-samples]")
    assert int(page.get_attribute("#temp-graph", "data-samples")) >= 1
    before = page.inner_text("#t-hotend")
    target = h.daemon.api("GET", "/status")["presets"]["PLA"]["hotend_c"]
    page.click("#presets button:has-text('PLA')")
    page.wait_for_selector(f"#t-hotend:has-text('/ {target:.0f} °C')")
    poll(lambda: number(page, "#t-hotend") > target / 2, "the hotend heats")
    after = page.inner_text("#t-hotend")
    assert before != after and f"M104 S{target:g}" in h.job_lines()
    page.click("[data-act=cooldown]")
    page.wait_for_selector("#t-hotend:has-text('/ 0 °C')")


def test_upload_prints_to_100_percent_then_the_bed_is_confirmed_and_the_next_job_starts(host, page, tmp_path):
    h = host()
    log_in(page, h)
    gcode = tmp_path / "first.gcode"
    gcode.write_text("G28\n" + moves(40))
    page.set_input_files("#files", str(gcode))
    page.click("#upload-form button")
    page.wait_for_selector("#upload-result:has-text('first.gcode')")
    first = wait_job(page, "printing")
    page.wait_for_selector(f'#queue li[data-job="{first}"] .job-progress:has-text("%")')
    page.wait_for_selector(f'#history td:has-text("#{first} first.gcode")', timeout=60_000)
    assert page.inner_text(f'#history tr:has-text("#{first} ") td:nth-child(2)') == "done"
    assert page.inner_text(f'#history tr:has-text("#{first} ") td:nth-child(3)') == "100 %"
    assert h.job_lines() == ["G28"] + moves(40).splitlines()  # every line once, in order
    # The part is on the bed: the next upload waits until someone says it is clear.
    second = tmp_path / "second.gcode"
    second.write_text("M117 second\n" + moves(5))
    page.set_input_files("#files", str(second))
    page.click("#upload-form button")
    waiting = wait_job(page, "ready")
    page.wait_for_selector(f"#bed-clear:not([hidden]) #bed-clear-text:has-text('Job {waiting} waits')")
    time.sleep(1.0)
    assert "M117 second" not in h.job_lines()
    page.click("#bed-clear-button")
    page.wait_for_selector(f'#history td:has-text("#{waiting} second.gcode")', timeout=60_000)
    assert h.job_lines()[-6:] == ["M117 second"] + moves(5).splitlines()
    # The second job on the same link counts its own lines (it showed 783 %: the first's too).
    assert page.inner_text(f'#history tr:has-text("#{waiting} ") td:nth-child(3)') == "100 %"


def test_pause_resume_and_emergency_stop_from_the_page(host, page, tmp_path):
    h = host(settings="speedup=5&emergency_parser=1")
    log_in(page, h)
    gcode = tmp_path / "long.gcode"
    gcode.write_text("M104 S200\n" + moves(400))  # 80 s at speedup 5: time to pause, resume and stop
    page.set_input_files("#files", str(gcode))
    page.click("#upload-form button")
    job = wait_job(page, "printing")
    page.click(f'#queue li[data-job="{job}"] button:has-text("Pause")')
    page.wait_for_selector(f'#queue li[data-job="{job}"] .job-state:has-text("paused")')
    def settled():  # the lines already in the firmware's buffer run out first
        before = len(h.job_lines())
        time.sleep(0.6)
        return len(h.job_lines()) == before

    poll(settled, "the buffered moves ran out")
    held = len(h.job_lines())
    time.sleep(1.0)  # five moves' worth: a paused printer runs none
    assert len(h.job_lines()) == held < 401
    page.click(f'#queue li[data-job="{job}"] button:has-text("Resume")')
    page.wait_for_selector(f'#queue li[data-job="{job}"] button:has-text("Pause")')
    poll(lambda: len(h.job_lines()) > held, "the print went on after resume")
    page.click("#estop")
    page.wait_for_selector(f'#history td:has-text("#{job} long.gcode")')
    assert page.inner_text(f'#history tr:has-text("#{job} ") td:nth-child(2)') == "failed"
    page.wait_for_selector("#state[data-state='error'], #state[data-state='disconnected'], #state[data-state='connecting']")
    assert "M112" in h.log.read_text().splitlines()
    assert len(h.job_lines()) < 402


def test_the_3d_view_of_a_job_planned_from_the_page_turns_and_zooms(host, page, tmp_path):
    h = host()
    job = yaml.safe_load((EXAMPLES / "ulna" / "job.yaml").read_text())
    job["resolution"], job["regions"] = 16, job["regions"][:1]  # quick to plan; the mesh stays ../meshes/ulna.stl
    job["output"] = dict(job.get("output") or {}, preview=False)
    picked = tmp_path / "picked"
    picked.mkdir()
    (picked / "job.yaml").write_text(yaml.safe_dump(job))
    shutil.copy(EXAMPLES / "meshes" / "ulna.stl", picked / "ulna.stl")
    log_in(page, h)
    page.uncheck("#upload-print")
    page.set_input_files("#files", [str(picked / "job.yaml"), str(picked / "ulna.stl")])
    page.click("#upload-form button")
    page.wait_for_selector("#upload-result:has-text('job.yaml')")
    job_id = wait_job(page, "ready", timeout_s=120)  # planned at nice 10: slow on a loaded machine
    page.click(f'#queue li[data-job="{job_id}"] a')
    page.wait_for_selector("#view3d[data-drawn]")
    page.wait_for_selector("#job-report dt:has-text('Fidelity')")
    assert "clean" in page.inner_text("#job-report") and int(page.get_attribute("#view3d", "data-drawn")) > 100
    box = page.locator("#view3d").bounding_box()
    before = page.locator("#view3d").screenshot()
    yaw = float(page.get_attribute("#view3d", "data-yaw"))
    page.mouse.move(box["x"] + box["width"] / 2, box["y"] + box["height"] / 2)
    page.mouse.down()
    page.mouse.move(box["x"] + box["width"] / 2 + 120, box["y"] + box["height"] / 2 + 40, steps=8)
    page.mouse.up()
    poll(lambda: abs(number(page, "#view3d", "data-yaw") - yaw) > 1, "the view turned")
    page.mouse.wheel(0, -400)
    poll(lambda: number(page, "#view3d", "data-zoom") > 1.2, "the view zoomed")
    assert page.locator("#view3d").screenshot() != before
    page.select_option("#colour-by", "kind")
    page.wait_for_selector("#view-legend:has-text('vertical')")
    assert "level 0" not in page.inner_text("#view-legend")


def test_names_and_reports_from_clients_show_as_text_and_odd_reports_do_not_break_the_page(host, page):
    import json as _json

    from test_daemon import make_tar

    h = host()
    name = '<img src=x onerror="document.title=\'pwned\'">.gcode'
    report = {"warnings": ["<b>bold</b>", 5], "material": {"filament_mm": "x", "mass_g": None},
              "solve": {"fidelity": "NaN"}, "arxels": [1, 2], "estimate": {"print_s": 12}}
    body = make_tar({"submit.json": _json.dumps({"name": name, "print": False}).encode(),
                     "print.gcode": b"G28\nG1 X1 Y1 Z1 E1 F600\n", "report.json": _json.dumps(report).encode()})
    status, _, answer = fetch(h.port, "POST", "/jobs", {"X-Api-Key": TOKEN}, body)
    assert status == 201, answer
    log_in(page, h)
    page.wait_for_selector(f"#queue li a:has-text('{name[:10]}')")
    title = page.title()
    page.click("#queue li a")
    page.wait_for_selector("#job-warnings li:has-text('<b>bold</b>')")
    assert page.locator("#job-warnings b").count() == 0 and page.locator("img").count() == 0
    assert page.inner_text("#job-title").endswith(name) and page.title() == title == "arxeld"
    assert "– m of filament" in page.inner_text("#job-report")


def test_the_page_fits_a_390_pixel_phone(host, browser, tmp_path):
    h = host()
    context = browser.new_context(viewport={"width": 390, "height": 844}, device_scale_factor=2, is_mobile=True,
                                  has_touch=True)
    pg = context.new_page()
    try:
        log_in(pg, h)
        pg.wait_for_selector("#dashboard:not([hidden])")
        pg.wait_for_selector("#presets button")
        width = pg.evaluate("document.documentElement.scrollWidth")
        assert width <= 390, f"the dashboard is {width} px wide"
        for scroll in (0, 100_000):  # the top of the page, and its end: STOP is inside the screen
            pg.mouse.wheel(0, scroll)
            pg.wait_for_timeout(200)
            box = pg.locator("#estop").bounding_box()
            assert 0 <= box["y"] and box["y"] + box["height"] <= 844 and box["x"] + box["width"] <= 390, box
        pg.screenshot(path=str(tmp_path / "phone.png"), full_page=True)
    finally:
        context.close()


# -- the page's HTTP side, without a browser ------------------------------------------------------

def fetch(port, method, path, headers=None, body=None, source="127.0.0.1"):
    import http.client

    conn = http.client.HTTPConnection("127.0.0.1", port, timeout=10, source_address=(source, 0))
    try:
        conn.request(method, path, body=body, headers=headers or {})
        resp = conn.getresponse()
        return resp.status, {k.lower(): v for k, v in resp.getheaders()}, resp.read()
    finally:
        conn.close()


def test_page_files_are_public_gzipped_cached_and_locked_down(host):
    import gzip

    port = host().port
    status, headers, body = fetch(port, "GET", "/")
    assert status == 200 and headers["content-type"].startswith("text/html") and b"/ui/app.js" in body
    assert "script-src 'self'" in headers["content-security-policy"] and headers["x-content-type-options"] == "nosniff"
    status, zipped, body = fetch(port, "GET", "/ui/app.js", {"Accept-Encoding": "gzip, br"})
    assert status == 200 and zipped["content-encoding"] == "gzip" and b"EventSource" in gzip.decompress(body)
    status, plain, body = fetch(port, "GET", "/ui/app.js", {"Accept-Encoding": "gzip;q=0, identity"})
    assert "content-encoding" not in plain and b"EventSource" in body and plain["etag"] != zipped["etag"]
    status, headers, _ = fetch(port, "GET", "/ui/app.js", {"If-None-Match": zipped["etag"], "Accept-Encoding": "gzip"})
    assert status == 304 and "content-length" not in headers  # a 304's length would be the file's
    assert fetch(port, "GET", "/ui/app.js", {"If-None-Match": plain["etag"], "Accept-Encoding": "gzip"})[0] == 200
    assert fetch(port, "GET", "/ui/nope.js")[0] == 404
    for path in ("/ui/..%2Fapi.py", "/ui/__init__.py"):  # not a page file's name: the API's rule
        assert fetch(port, "GET", path)[0] == 401, path
    assert fetch(port, "POST", "/ui/app.js", {"X-Api-Key": TOKEN}, b"{}")[0] == 405
    assert fetch(port, "GET", "/status")[0] == 401  # the page is public, the API is not


def test_the_session_cookie_stands_for_the_token_and_changes_need_the_page_header(host):
    h = host()
    port = h.port
    status, headers, _ = fetch(port, "POST", "/session", {"Content-Type": "application/json"},
                               b'{"token": "' + TOKEN.encode() + b'"}')
    cookie = headers["set-cookie"]
    assert status == 200 and "HttpOnly" in cookie and "SameSite=Strict" in cookie and TOKEN not in cookie
    jar = {"Cookie": cookie.split(";")[0]}
    assert fetch(port, "GET", "/jobs", jar)[0] == 200
    assert fetch(port, "POST", "/printer/bed-clear", jar, b"{}")[0] == 403  # what a foreign page's form could send
    assert fetch(port, "POST", "/printer/bed-clear", jar | {"X-Requested-With": "arxeld"}, b"{}")[0] == 200
    forged = {"Cookie": "arxeld_session=" + "0" * 64}
    assert fetch(port, "GET", "/jobs", forged)[0] == 401
    # A page on another port of this host can set a cookie of the same name with a longer path,
    # which the browser sends first: the valid one still counts.
    assert fetch(port, "GET", "/jobs", {"Cookie": "arxeld_session=tossed; " + jar["Cookie"]})[0] == 200
    as_json = {"Content-Type": "application/json"}
    for bad in (b'{"token": 5}', b'[]', b'{"token": "x", "more": 1}', b"not json", b"[" * 3000,
                b'{"token": NaN}', b'{"token": 1e999}'):
        assert fetch(port, "POST", "/session", as_json, bad)[0] == 400, bad[:20]  # a refusal, never a 500
    assert fetch(port, "POST", "/session", as_json, b'{"token": "\\ud800"}')[0] == 401
    assert fetch(port, "POST", "/session", as_json, b"{" * 5000)[0] == 413  # no body that size without the token
    # With the token, bodies may be larger: an integer too long to convert is still a 400.
    huge = b'{"commands": ["M105"], "timeout_s": 1' + b"0" * 5000 + b"}"
    assert fetch(port, "POST", "/printer/gcode", {"X-Api-Key": TOKEN}, huge)[0] == 400
    # A foreign page can send text/plain without asking: such a login is refused unread.
    assert fetch(port, "POST", "/session", {"Content-Type": "text/plain"}, b'{"token": "guess"}')[0] == 415
    guesser = "127.0.0.3"
    wrong = [fetch(port, "POST", "/session", as_json, b'{"token": "guess"}', source=guesser)[0] for _ in range(11)]
    assert wrong == [401] * 10 + [429]
    right = b'{"token": "' + TOKEN.encode() + b'"}'
    assert fetch(port, "POST", "/session", as_json, right, source=guesser)[0] == 429  # it waits a minute ...
    assert fetch(port, "POST", "/session", as_json, right, source="127.0.0.2")[0] == 200  # ... the owner does not
    assert fetch(port, "GET", "/jobs", jar)[0] == 200  # a session already made still works



def test_wrong_tokens_in_headers_and_logins_share_one_limit_per_address(host):
    """A guesser gets ten wrong tokens a minute in all, whether it sends them in X-Api-Key,
    in Authorization: Bearer or to the login: then even the right token gets a 429 from its
    address, and the owner elsewhere is not locked out."""
    port = host().port
    as_json = {"Content-Type": "application/json"}
    guesser = "127.0.0.4"
    tries = [fetch(port, "GET", "/jobs", {"X-Api-Key": f"guess-{i}"}, source=guesser)[0] for i in range(4)]
    tries += [fetch(port, "GET", "/jobs", {"Authorization": f"Bearer guess-{i}"}, source=guesser)[0] for i in range(3)]
    tries += [fetch(port, "POST", "/session", as_json, b'{"token": "guess"}', source=guesser)[0] for _ in range(3)]
    assert tries == [401] * 10
    assert fetch(port, "GET", "/jobs", {"X-Api-Key": TOKEN}, source=guesser)[0] == 429
    assert fetch(port, "POST", "/session", as_json, b'{"token": "' + TOKEN.encode() + b'"}', source=guesser)[0] == 429
    assert fetch(port, "GET", "/jobs", {"X-Api-Key": TOKEN}, source="127.0.0.5")[0] == 200
    assert fetch(port, "GET", "/jobs", source="127.0.0.6")[0] == 401  # no token at all is no guess
    assert all(fetch(port, "GET", "/jobs", source="127.0.0.6")[0] == 401 for _ in range(12))

def test_without_the_token_a_flood_cannot_lock_out_the_socket_or_a_client_with_it(host):
    import socket as pysocket

    h = host()
    flood = []
    try:
        for _ in range(260):  # more than all the slots: heads sent, bodies trickling
            s = pysocket.create_connection(("127.0.0.1", h.port))
            s.sendall(b"POST /session HTTP/1.1\r\nContent-Type: application/json\r\nContent-Length: 4000\r\n\r\n{")
            flood.append(s)
        assert h.daemon.api("GET", "/status")["link"]  # arxelctl's socket still answers
        assert fetch(h.port, "GET", "/jobs", {"X-Api-Key": TOKEN})[0] == 200
        # A refusal with Expect: 100-continue is answered at once, before any body.
        s = pysocket.create_connection(("127.0.0.1", h.port), timeout=3)
        s.sendall(b"POST /jobs HTTP/1.1\r\nContent-Length: 1000\r\nExpect: 100-continue\r\n\r\n")
        assert s.recv(200).startswith(b"HTTP/1.1 401")
        s.close()
        # A route's pattern matches the whole path: a trailing newline is not the page's file.
        s = pysocket.create_connection(("127.0.0.1", h.port), timeout=3)
        s.sendall(b"GET /ui/app.js\n HTTP/1.1\r\n\r\n")
        assert s.recv(200).startswith(b"HTTP/1.1 401")
        s.close()
    finally:
        for s in flood:
            s.close()


def test_a_job_uploaded_by_file_name_uses_the_uploaded_copy_and_nothing_outside(host, tmp_path):
    from test_daemon import make_tar

    h = host()
    job = yaml.safe_load((EXAMPLES / "ulna" / "job.yaml").read_text())
    job["mesh"] = str(tmp_path / "elsewhere" / "ulna.stl")  # a path on the person's machine
    job["regions"] = job["regions"][:1]
    body = make_tar({"submit.json": b'{"name": "picked", "print": false}', "job.yaml": yaml.safe_dump(job).encode(),
                     "ulna.stl": (EXAMPLES / "meshes" / "ulna.stl").read_bytes()})
    status, _, answer = fetch(h.port, "POST", "/jobs", {"X-Api-Key": TOKEN}, body)
    assert status == 201, answer
    stored = yaml.safe_load((h.daemon.state / "jobs" / "1" / "input" / "job.yaml").read_text())
    assert stored["mesh"] == "ulna.stl"
    job["mesh"] = "../meshes/femur.stl"  # a name that was not uploaded stays refused
    body = make_tar({"submit.json": b'{"name": "bad"}', "job.yaml": yaml.safe_dump(job).encode(),
                     "ulna.stl": b"solid x\nendsolid x\n"})
    status, _, answer = fetch(h.port, "POST", "/jobs", {"X-Api-Key": TOKEN}, body)
    assert status == 400 and b"femur" in answer
    for profile in ("a\0b", "p.yaml/"):  # a NUL byte, and a name that is a folder: refused, never a 500
        body = make_tar({"submit.json": b'{"name": "bad"}', "job.yaml": yaml.safe_dump(dict(job, profile=profile,
                         mesh="ulna.stl")).encode(), "ulna.stl": (EXAMPLES / "meshes" / "ulna.stl").read_bytes()})
        assert fetch(h.port, "POST", "/jobs", {"X-Api-Key": TOKEN}, body)[0] == 400, profile
    # Through an SSH tunnel the socket asks no token: a change a browser sends from another
    # page (it names it in Origin) is refused unless the page's header comes with it.
    from test_daemon import raw_request
    foreign = (b"POST /printer/bed-clear HTTP/1.1\r\nOrigin: http://evil.example\r\nContent-Type: text/plain\r\n"
               b"Content-Length: 2\r\n\r\n{}")
    assert raw_request(h.daemon.sock, foreign)[0] == 403
    assert raw_request(h.daemon.sock, foreign.replace(b"Origin:", b"X-Requested-With: arxeld\r\nOrigin:"))[0] == 200
    job["regions"] = 5  # not a list: the schema's one-line refusal, not a crash in the renaming
    body = make_tar({"submit.json": b'{"name": "bad"}', "job.yaml": yaml.safe_dump(job).encode()})
    status, _, answer = fetch(h.port, "POST", "/jobs", {"X-Api-Key": TOKEN}, body)
    assert status == 400 and b"regions" in answer
