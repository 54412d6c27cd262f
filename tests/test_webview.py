"""The live web view (issue 13) in a real headless browser: Debian's Chromium driven by
selenium (.ci/run installs both when absent). The page loads, shows an estimate the test pushes
within 1 s, the readings, the failsafe and the link; a screenshot is kept in test-artefacts/.
And the view fed by a replayed dataset and by the live path, read as the browser reads it."""

import json
import os
import shutil
import threading
import time
import urllib.request
from pathlib import Path

import numpy as np
import pytest

from hippoloc.config import load_tank_config
from hippoloc.errors import HippolocError
from hippoloc.ops.webview import LiveView, parse_web_address

ARTEFACTS = Path(__file__).resolve().parents[1] / "test-artefacts"
CHROMIUM, CHROMEDRIVER = "/usr/bin/chromium", "/usr/bin/chromedriver"


# .ci/run sets this: there the browser test must run, and a missing browser is a failure
REQUIRE_BROWSER = os.environ.get("HIPPOLOC_REQUIRE_BROWSER") == "1"


def _browser():
    if not (shutil.which("chromium") and shutil.which("chromedriver")):
        if REQUIRE_BROWSER:
            pytest.fail("HIPPOLOC_REQUIRE_BROWSER=1 but Debian's chromium and chromium-driver are not installed")
        pytest.skip("the browser test needs Chromium: apt install chromium chromium-driver, then run "
                    "pytest tests/test_webview.py")
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    opts = webdriver.ChromeOptions()
    opts.binary_location = CHROMIUM
    for flag in ("--headless", "--no-sandbox", "--disable-gpu", "--disable-dev-shm-usage",
                 "--disable-background-networking", "--disable-component-update", "--disable-sync",
                 "--no-first-run", "--window-size=1200,700"):
        opts.add_argument(flag)
    return webdriver.Chrome(service=Service(CHROMEDRIVER), options=opts)


def _text(driver, element_id):
    return driver.find_element("id", element_id).text


def _wait(driver, element_id, expected, timeout_s):
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout_s:
        if expected in _text(driver, element_id):
            return time.monotonic() - t0
        time.sleep(0.02)
    raise AssertionError(f"#{element_id} never showed {expected!r} (it shows {_text(driver, element_id)!r})")


def test_the_page_shows_a_pushed_estimate_within_a_second(example_tank):
    tank = load_tank_config(example_tank)
    status = {"failsafe": False, "reason": None, "link": {"autopilot": "ardupilot", "alive": True, "sent": 12}}
    view = LiveView("127.0.0.1:0", tank, status=lambda: dict(status), log=lambda m: None).start()
    driver = _browser()
    try:
        driver.get(view.url)
        _wait(driver, "title", "gantry-tank 4 x 2.4 m", 10)            # the snapshot arrived
        _wait(driver, "link", "ardupilot alive, 12 positions sent", 5)
        pushed = time.monotonic()
        view.estimate(12.5, [1.234, 0.567, 0.4], np.diag([0.0004, 0.0001, 0.0]))
        # SSE to the page is milliseconds; 1 s is the bound, met with a wide margin
        # even on a loaded machine
        shown = _wait(driver, "pos", "x 1.234 y 0.567 z 0.400 m", 5)
        assert time.monotonic() - pushed < 1.0, shown
        assert _text(driver, "sigma") == "4.0 x 2.0 cm"                 # 2-sigma of 2 cm and 1 cm
        assert _text(driver, "integrity") == "-"                        # no integrity pushed yet
        view.estimate(12.55, [1.234, 0.567, 0.4], np.diag([0.0004, 0.0001, 0.0]), hpl_m=0.075, state="ok")
        _wait(driver, "integrity", "ok, protection 7.5 cm", 3)
        view.estimate(12.6, [1.234, 0.567, 0.4], np.diag([0.0004, 0.0001, 0.0]), hpl_m=0.31, state="degraded",
                      reason="acoustic: 60 % of the last 5 s rejected")
        _wait(driver, "integrity", "DEGRADED, protection 31.0 cm (acoustic: 60 % of the last 5 s rejected)", 3)
        view.estimate(12.65, [1.234, 0.567, 0.4], np.diag([0.0004, 0.0001, 0.0]), hpl_m=float("inf"),
                      state="lost", reason="no measurement used for 2.1 s")
        _wait(driver, "integrity", "LOST (no measurement used for 2.1 s)", 3)
        view.measurement("rss", 12.5, {"rss_db": np.array([-30.0, -41.5, np.nan, -52.0]),
                                       "snr_db": np.array([35.0, 22.0, 3.0, 12.0])})
        _wait(driver, "rbody", "B2 -41.5 22.0", 2)
        assert "B3 - 3.0" in _text(driver, "rbody")                    # a missing reading: no number
        view.measurement("tdoa", 12.6, {"pair": ["A1", "A2"], "flag": "ok", "sigma_us": 0.42})
        view.measurement("tdoa", 12.7, {"pair": ["A2", "A3"], "flag": "poor", "sigma_us": float("nan")})
        _wait(driver, "rbody", "A2-A3 poor -", 2)
        assert "A1-A2 ok 0.42" in _text(driver, "rbody") and _text(driver, "rhead2") == "TDOA"
        status.update(failsafe=True, reason="no estimate for 0.5 s")
        _wait(driver, "failsafe", "HOLD (no estimate for 0.5 s)", 3)
        ARTEFACTS.mkdir(exist_ok=True)
        driver.save_screenshot(str(ARTEFACTS / "live-view.png"))
        assert (ARTEFACTS / "live-view.png").read_bytes()[:4] == b"\x89PNG"
        cx = float(driver.find_element("id", "dot").get_attribute("cx"))
        assert cx == pytest.approx(1.234)
    finally:
        driver.quit()
        view.close()


def _events(url, n, timeout_s=20):
    """The first ``n`` messages of the view's event stream, as a browser receives them."""
    out = []
    with urllib.request.urlopen(url + "events", timeout=timeout_s) as r:
        for raw in r:
            line = raw.decode().strip()
            if line.startswith("data: "):
                out.append(json.loads(line[6:]))
                if len(out) >= n:
                    break
    return out


def test_the_view_with_a_replayed_dataset(sim_inside, tmp_path):
    """localize --source --realtime --web: estimates with the truth beside them, RSS readings."""
    from hippoloc.dataset import load_dataset
    from hippoloc.localization.live import localize_dataset

    urls = []
    run = threading.Thread(target=localize_dataset, args=(load_dataset(sim_inside),),
                           kwargs=dict(realtime=True, speed=8.0, out=tmp_path / "e.csv", web="127.0.0.1:0",
                                       log=lambda m: urls.append(m.split()[-1]) if m.startswith("live view") else None),
                           daemon=True)
    run.start()
    t0 = time.monotonic()
    while not urls and time.monotonic() - t0 < 10:
        time.sleep(0.05)
    msgs = _events(urls[0], 40)
    run.join(60)
    kinds = {m["type"] for m in msgs}
    assert msgs[0]["type"] == "snapshot" and {"estimate", "rss"} <= kinds
    est = [m for m in msgs if m["type"] == "estimate"]
    assert all("truth" in m and len(m["p"]) == 3 for m in est[1:])
    # each estimate carries its integrity (state, protection level, reason)
    assert all(m["state"] in ("ok", "degraded", "lost") and "reason" in m for m in est)
    assert all(m["hpl"] > 0.01 for m in est if m["state"] != "lost")
    err = [np.hypot(m["p"][0] - m["truth"][0], m["p"][1] - m["truth"][1]) for m in est if "truth" in m]
    assert np.median(err) < 0.3


def test_the_view_of_the_live_path_and_its_address_rules(sim_inside, tmp_path, capsys):
    """localize --live --fake-sdr --web through the CLI, and the refusals."""
    from hippoloc.cli import main

    for address, message in (("0.0.0.0:8080", "--web-remote"), ("80a", r"expected \[ADDR:\]PORT"),
                             ("127.0.0.1:70000", "outside 0-65535")):
        with pytest.raises(HippolocError, match=message):
            parse_web_address(address)
    assert parse_web_address("0.0.0.0:8080", allow_remote=True) == ("0.0.0.0", 8080)
    assert parse_web_address("8080") == ("127.0.0.1", 8080)
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    result = {}
    run = threading.Thread(target=lambda: result.update(rc=main(
        ["localize", "--live", "--tank", str(sim_inside / "tank.toml"), "--fake-sdr", str(sim_inside),
         "--duration", "6", "--web", f"127.0.0.1:{port}", "--out", str(tmp_path / "live.csv")])), daemon=True)
    run.start()
    t0 = time.monotonic()
    msgs = None
    while time.monotonic() - t0 < 15 and msgs is None:
        try:
            msgs = _events(f"http://127.0.0.1:{port}/", 80)
        except OSError:
            time.sleep(0.1)
    run.join(60)
    assert result.get("rc") == 0 and msgs is not None
    assert {"estimate", "rss", "status"} <= {m["type"] for m in msgs}
    assert "live view at http://127.0.0.1:" in capsys.readouterr().err


def test_a_port_in_use_is_one_line(example_tank):
    import socket

    tank = load_tank_config(example_tank)
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        port = s.getsockname()[1]
        with pytest.raises(HippolocError, match=f"--web 127.0.0.1:{port}: cannot listen"):
            LiveView(f"127.0.0.1:{port}", tank, log=lambda m: None).start()


def test_a_flood_of_connections_cannot_take_the_pipelines_descriptors():
    """~1,150 loopback connections took every descriptor of a service (1,024): accept failed
    and the pipeline's next open ended the run (issue 21). The view holds at most
    MAX_CONNECTIONS; the rest are closed as they are accepted, the listener survives, and once
    the flood is gone a browser is served again."""
    import socket
    import urllib.request

    pytest.importorskip("aiohttp")
    from hippoloc.config import load_tank_config
    from hippoloc.ops.webview import MAX_CONNECTIONS

    view = LiveView("127.0.0.1:0", load_tank_config(ARTEFACTS.parent / "hippoloc" / "examples" / "tank.toml")).start()
    flood = []
    try:
        for _ in range(3 * MAX_CONNECTIONS):
            s = socket.create_connection(("127.0.0.1", view.port), timeout=5)
            flood.append(s)
        deadline = time.monotonic() + 10
        c = view.connections
        # beyond the bound each newcomer either takes an idle one's place (evicted) or is refused
        while c.refused + c.evicted < 2 * MAX_CONNECTIONS - 5 and time.monotonic() < deadline:
            time.sleep(0.05)
        assert c.active <= MAX_CONNECTIONS, c.active
        assert c.refused + c.evicted >= 2 * MAX_CONNECTIONS - 5, (c.refused, c.evicted)
        for s in flood:
            s.close()
        flood.clear()
        while view.connections.active > 0 and time.monotonic() < deadline:
            time.sleep(0.05)
        with urllib.request.urlopen(f"http://127.0.0.1:{view.port}/state", timeout=5) as r:
            assert r.status == 200 and b"snapshot" in r.read()
    finally:
        for s in flood:
            s.close()
        view.close()


def _view():
    from hippoloc.config import load_tank_config

    said = []
    view = LiveView("127.0.0.1:0", load_tank_config(ARTEFACTS.parent / "hippoloc" / "examples" / "tank.toml"),
                    log=said.append).start()
    return view, said


def test_idle_connections_cannot_lock_the_operators_browser_out():
    """64 connections that sent nothing locked every browser out (issue 32): at the bound, the
    oldest connection that has not sent a request makes room, so a browser is served however
    many idle sockets are held; the bound itself holds."""
    import socket
    import urllib.request

    pytest.importorskip("aiohttp")
    from hippoloc.ops.webview import MAX_CONNECTIONS

    view, _ = _view()
    idle = []
    try:
        for _ in range(MAX_CONNECTIONS + 6):
            idle.append(socket.create_connection(("127.0.0.1", view.port), timeout=5))
        deadline = time.monotonic() + 10
        while view.connections.evicted < 6 and time.monotonic() < deadline:
            time.sleep(0.05)
        for _ in range(3):                      # the operator's browser, again and again
            with urllib.request.urlopen(f"http://127.0.0.1:{view.port}/state", timeout=5) as r:
                assert r.status == 200 and b"snapshot" in r.read()
        assert view.connections.active <= MAX_CONNECTIONS and view.connections.evicted >= 6
    finally:
        for s in idle:
            s.close()
        view.close()


def test_a_connection_without_a_request_is_closed_after_the_header_timeout(monkeypatch):
    """A connection that sends nothing (or a request head too slowly) is closed after
    HEADER_TIMEOUT_S (shortened here); one that sent its request head in time is served on
    and kept (an event stream stays open past the timeout)."""
    import socket

    pytest.importorskip("aiohttp")
    import hippoloc.ops.webview as webview

    monkeypatch.setattr(webview, "HEADER_TIMEOUT_S", 0.3)
    view, _ = _view()
    try:
        silent = socket.create_connection(("127.0.0.1", view.port), timeout=5)
        slow = socket.create_connection(("127.0.0.1", view.port), timeout=5)
        slow.sendall(b"GET /state HTTP/1.1\r\nHost: x\r\n")          # the head never ends
        stream = socket.create_connection(("127.0.0.1", view.port), timeout=5)
        stream.sendall(b"GET /events HTTP/1.1\r\nHost: x\r\n\r\n")
        assert silent.recv(100) == b""                                 # closed by the server
        assert slow.recv(100) == b""
        time.sleep(0.6)                                                # twice the timeout
        got = b""
        while b"snapshot" not in got:
            part = stream.recv(65536)
            assert part, got                  # not closed: it sent its request in time
            got += part
        assert got.startswith(b"HTTP/1.1 200")
        assert view.connections.timed_out >= 2
    finally:
        for s in (silent, slow, stream):
            s.close()
        view.close()


def test_an_over_long_request_line_is_one_line_in_the_log(capfd):
    """A request line over 8190 bytes printed aiohttp's traceback into the run's log (issue
    32): the client gets aiohttp's 400, the log one line, said once however often it comes."""
    import socket

    pytest.importorskip("aiohttp")
    view, said = _view()
    try:
        for _ in range(3):
            s = socket.create_connection(("127.0.0.1", view.port), timeout=5)
            s.sendall(b"GET /" + b"a" * 20000 + b" HTTP/1.1\r\nHost: x\r\n\r\n")
            assert s.recv(100).startswith(b"HTTP/1.0 400")
            s.close()
    finally:
        view.close()
    bad = [line for line in said if "bad request" in line]
    assert len(bad) == 1 and "LineTooLong" in bad[0], said
    assert "Traceback" not in capfd.readouterr().err
