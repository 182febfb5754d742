"""The therapist's screen in a real headless Chromium against the real system.

* ``screen_system`` (module) — a router, ``gateway --device sim``, learner (its registry seeded
  with a current door model, so the page has a band to draw) and assist as processes on the
  secure bus, and ``rehab api`` serving the page on a free port; admin, therapist and viewer
  tokens. The API holds one telemetry stream per token, so a test can see the page's stream
  take the slot and give it back.
* ``browser`` (module) — Debian's ``chromium`` driven by its ``chromedriver`` through selenium,
  headless, with a fresh profile and no way to resolve any host but the service's address.
  Skips, saying what is missing, when selenium, the browser or its driver is not installed
  (``./run tests`` installs them: Chromium with apt-get as root, selenium with the test extra).
* ``shots`` — where screenshots go (``REHAB_SCREENSHOTS`` or the test's tmp dir); each path is
  printed.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import tempfile
from dataclasses import dataclass
from pathlib import Path

import httpx
import pytest

from rehab.processes import ProcessGroup, free_port, wait_until

ROOT = Path(__file__).resolve().parents[2]
DEVICE = "hd2-screen"
CHROMIUM = os.environ.get("REHAB_CHROMIUM", "/usr/bin/chromium")
CHROMEDRIVER = os.environ.get("REHAB_CHROMEDRIVER", "/usr/bin/chromedriver")
#: What the machine's closed network needs (see the environment notes): no first-run, sync,
#: component updates or background connections, a fresh profile.
CHROMIUM_FLAGS = ("--headless", "--no-sandbox", "--disable-gpu", "--disable-quic",
                  "--no-first-run", "--disable-background-networking",
                  "--disable-component-update", "--disable-sync", "--disable-extensions",
                  "--disable-dev-shm-usage", "--window-size=1600,1250",
                  "--enable-precise-memory-info", "--js-flags=--expose-gc",
                  # no host resolves but the service's: the page must need nothing else
                  "--host-resolver-rules=MAP * ~NOTFOUND, EXCLUDE 127.0.0.1")


def browser_unavailable() -> str | None:
    """Why the browser tests cannot run here (None: they can)."""
    try:
        import selenium  # noqa: F401
    except ImportError:
        return "selenium is not installed (it is in the test extra: pip install -e '.[test]')"
    for path, package in ((CHROMIUM, "chromium"), (CHROMEDRIVER, "chromium-driver")):
        if not (os.path.isfile(path) and os.access(path, os.X_OK)):
            return (f"{path} is not installed: Debian's {package} is needed (./run tests "
                    f"installs it with apt-get when run as root)")
    return None


@dataclass
class ScreenSystem:
    url: str
    admin: str
    therapist: str
    viewer: str
    group: ProcessGroup

    def client(self, token: str | None = None) -> httpx.Client:
        headers = {"Authorization": f"Bearer {token}"} if token else {}
        return httpx.Client(base_url=self.url, timeout=10.0, headers=headers)


def _seed_current_model(data_dir: Path) -> str:
    from learner.registry import ModelRegistry
    from tests.integration.conftest import door_package

    registry = ModelRegistry(data_dir / "models")
    package = door_package(0)
    version = registry.add(package, metadata=package.metadata)
    registry.promote("door", version.version_id)
    return version.version_id


@pytest.fixture(scope="module")
def screen_system(tmp_path_factory):
    reason = browser_unavailable()
    if reason:
        pytest.skip(reason)
    from rehab.run_credentials import RunCredentials

    root = tmp_path_factory.mktemp("screen")
    credentials = RunCredentials(root / "pki", (DEVICE,))
    group = ProcessGroup(root / "logs", cwd=ROOT, credentials=credentials)
    endpoint = credentials.endpoint(free_port())
    db, port = root / "clinic.sqlite3", free_port()
    _seed_current_model(root / "learner")
    try:
        group.start("router", "router", "--listen", endpoint, *credentials.router_args())
        group.start("gateway", "gateway", "--device", "sim", "--device-id", DEVICE, "--connect", endpoint)
        group.start("learner", "learner", "--data", str(root / "learner"), "--connect", endpoint)
        group.start("assist", "assist", "--device-id", DEVICE, "--connect", endpoint)
        admin = subprocess.run([sys.executable, "-m", "rehab.cli", "api", "create-admin-token",
                                "--db", str(db)], capture_output=True, text=True, check=True,
                               timeout=60).stdout.strip().splitlines()[0]
        group.start("api", "api", "--port", str(port), "--db", str(db), "--connect", endpoint,
                    env={"REHAB_API_TELEMETRY_STREAMS_PER_TOKEN": "1"})
        url = f"http://127.0.0.1:{port}"
        with httpx.Client(base_url=url, timeout=10.0,
                          headers={"Authorization": f"Bearer {admin}"}) as api:
            def answers(path: str) -> bool:
                try:
                    return api.get(path).status_code == 200
                except httpx.TransportError:
                    return False

            wait_until(lambda: answers("/health"), 60, "the API", check=group.check)
            wait_until(lambda: (d := api.get(f"/devices/{DEVICE}")).status_code == 200
                       and d.json()["online"] and d.json()["loop"], 60,
                       "the gateway online with a status", check=group.check)
            wait_until(lambda: answers("/models/door/versions"), 60, "the learner", check=group.check)
            tokens = {role: api.post("/tokens", json={"role": role, "label": f"screen {role}"}).json()["token"]
                      for role in ("therapist", "viewer")}
        yield ScreenSystem(url, admin, tokens["therapist"], tokens["viewer"], group)
    finally:
        group.stop_all(timeout_s=5.0)


@pytest.fixture(scope="module")
def browser(screen_system):
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    options = webdriver.ChromeOptions()
    options.binary_location = CHROMIUM
    profile = tempfile.mkdtemp(prefix="rehab-chromium-")
    for flag in (*CHROMIUM_FLAGS, f"--user-data-dir={profile}"):
        options.add_argument(flag)
    options.set_capability("goog:loggingPrefs", {"browser": "ALL"})
    driver = webdriver.Chrome(service=Service(CHROMEDRIVER), options=options)
    driver.set_page_load_timeout(20)
    try:
        yield driver
    finally:
        driver.quit()  # ends chromedriver and every Chromium process it started
        shutil.rmtree(profile, ignore_errors=True)


@pytest.fixture(scope="module")
def shots(tmp_path_factory):
    given = os.environ.get("REHAB_SCREENSHOTS")
    directory = Path(given) if given else tmp_path_factory.mktemp("screenshots")
    directory.mkdir(parents=True, exist_ok=True)
    return directory
