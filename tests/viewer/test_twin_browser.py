"""Headless Chromium opens the digital twin page (GET / embeds the viser viewer in an iframe), waits for the
scene, and saves a screenshot with the posed parts, the point cloud, the camera frustum and the grasp frames.
Set PARTPOSE_TWIN_SCREENSHOT=docs/twin.png to keep the picture."""

import os
import shutil
import tempfile
import time
from pathlib import Path

import pytest
import requests

CHROMIUM = Path("/usr/bin/chromium")
DRIVER = Path("/usr/bin/chromedriver")


def _chrome():
    if not CHROMIUM.exists() or not DRIVER.exists():
        pytest.skip("headless twin test needs /usr/bin/chromium and /usr/bin/chromedriver "
                    "(apt-get install chromium chromium-driver)")
    selenium = pytest.importorskip("selenium", reason="headless twin test needs selenium (pip install selenium)")
    del selenium
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    profile = tempfile.mkdtemp(prefix="partpose-chromium-")
    o = webdriver.ChromeOptions()
    o.binary_location = str(CHROMIUM)
    for a in ("--headless=new", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
              "--disable-background-networking", "--disable-component-update", "--disable-sync",
              "--disable-dev-shm-usage", "--use-angle=swiftshader", "--enable-unsafe-swiftshader",
              "--window-size=1280,800", f"--user-data-dir={profile}"):
        o.add_argument(a)
    return webdriver.Chrome(service=Service(str(DRIVER)), options=o), profile


def test_twin_page_shows_posed_parts(mini_catalog, lmo_image_bytes, lmo_depth_bytes, camera_json, tmp_path):
    from lmo_cell import write_lmo_cell
    from selenium.webdriver.common.by import By
    from serve_helpers import MINI, REPO, LiveServer, free_port, make_estimator

    from partpose.serve.app import ServeSettings, create_app
    from partpose.serve.cell import CellAdapter
    from partpose.serve.service import PoseService
    from partpose.viewer.twin import DigitalTwin

    driver, profile = _chrome()
    cell = CellAdapter.from_json(write_lmo_cell(tmp_path / "cell.json", MINI / "models",
                                                REPO / "examples" / "camera_lmo.json",
                                                MINI / "test" / "000002" / "depth" / "000003.png"))
    twin = DigitalTwin(mini_catalog, cell=cell, port=free_port())
    svc = PoseService(make_estimator(mini_catalog), mini_catalog, cell=cell)
    try:
        with LiveServer(create_app(svc, ServeSettings(warmup=False), twin=twin)) as s:
            files = {"image": ("rgb.png", lmo_image_bytes, "image/png"),
                     "depth": ("depth.png", lmo_depth_bytes, "image/png")}
            r = requests.post(s.url + "/v1/estimate", files=files, data={"camera": camera_json}, timeout=60)
            assert r.status_code == 200 and r.json()["poses"], r.text
            assert twin.wait_revision(1, timeout=60) and twin.last_error is None, twin.last_error

            driver.set_page_load_timeout(120)
            driver.get(s.url + "/")
            frame = driver.find_element(By.ID, "twin")
            assert frame.get_attribute("src") == f"http://127.0.0.1:{twin.port}/"
            driver.switch_to.frame(frame)
            t0 = time.time()
            while not driver.find_elements(By.TAG_NAME, "canvas"):  # the three.js canvas of the viser client
                assert time.time() - t0 < 150, "viser client did not create its canvas"
                time.sleep(0.5)
            while not twin.server.get_clients():  # the client registers after its first camera message
                assert time.time() - t0 < 150, "viser client did not connect"
                time.sleep(0.5)
            time.sleep(6)  # scene replay + software WebGL render
            driver.execute_script(  # hide the "software WebGL" notice for a clean picture
                "document.querySelectorAll('.mantine-Notification-root, [class*=Notification]')"
                ".forEach(e => e.style.display = 'none');")
            time.sleep(1)
            driver.switch_to.default_content()
            shot = tmp_path / "twin.png"
            driver.save_screenshot(str(shot))
    finally:
        driver.quit()
        twin.close()
        shutil.rmtree(profile, ignore_errors=True)

    import cv2
    import numpy as np

    im = cv2.imread(str(shot))
    assert im is not None and im.shape[1] == 1280
    view = im[40:, :]
    assert len(np.unique(view.reshape(-1, 3) // 16, axis=0)) > 50, "the 3D view looks blank"
    # the parts are drawn in the palette colours of the twin
    from partpose.viewer.twin import PALETTE

    near = 0
    for oid in {p["obj_id"] for p in r.json()["poses"]}:
        bgr = np.array(PALETTE[oid % len(PALETTE)])[::-1]
        near += int((np.abs(view.astype(int) - bgr).sum(axis=2) < 90).sum())
    assert near > 30, "no pixel has the colour of a detected part"
    keep = os.environ.get("PARTPOSE_TWIN_SCREENSHOT")
    if keep:
        shutil.copyfile(shot, keep)
