"""The web page in a real browser: Debian's Chromium driven by Playwright against `lidarplace serve` with its demo.

Screenshots go to var/screenshots/ (two of them are in docs/ui.md)."""

from __future__ import annotations

import base64
import io
import re
import shutil
import subprocess
import tarfile
from pathlib import Path

import numpy as np
import pytest
from playwright.sync_api import expect, sync_playwright
from test_service_support import Server

from lidarplace.service.auth import hash_key

ROOT = Path(__file__).resolve().parents[1]
SCREENSHOTS = ROOT / "var" / "screenshots"
KEY = "lp_ui_test_key"
CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
AXE = "axe-core@4.10.3"  # the accessibility checker, from the npm registry, for the tests only
AXE_SCRIPT = ROOT / "var" / "vendor" / AXE / "axe.min.js"


def axe_script() -> Path:
    if not AXE_SCRIPT.is_file():
        AXE_SCRIPT.parent.mkdir(parents=True, exist_ok=True)
        packed = subprocess.run(["npm", "pack", AXE, "--silent", "--pack-destination", str(AXE_SCRIPT.parent)],
                                capture_output=True, text=True, timeout=300, check=True).stdout.split()[-1]
        with tarfile.open(AXE_SCRIPT.parent / packed) as archive:
            AXE_SCRIPT.write_bytes(archive.extractfile("package/axe.min.js").read())
    return AXE_SCRIPT


@pytest.fixture(scope="module")
def page(tmp_path_factory):
    assert CHROMIUM, "Debian's chromium is missing: `make test` installs it (make system-deps)"
    data = tmp_path_factory.mktemp("ui") / "var"
    with Server(data, demo="true", api_key_hashes=f'["{hash_key(KEY)}"]') as server, sync_playwright() as playwright:
        browser = playwright.chromium.launch(executable_path=CHROMIUM, args=["--no-sandbox"])
        page = browser.new_page(viewport={"width": 1200, "height": 1400})
        page.goto(server.url)
        page.data = data
        yield page
        browser.close()


def painted_pixels(page, canvas: str) -> int:
    return page.evaluate("""(id) => {
        const canvas = document.getElementById(id);
        const pixels = canvas.getContext('2d').getImageData(0, 0, canvas.width, canvas.height).data;
        let painted = 0;
        for (let i = 3; i < pixels.length; i += 4) painted += pixels[i] > 0;
        return painted;
    }""", canvas)


def test_the_page_shows_the_demo_and_its_map_with_places_on_hover(page):
    SCREENSHOTS.mkdir(parents=True, exist_ok=True)
    expect(page.locator("#databases tbody tr")).to_have_count(1)
    expect(page.locator("#databases tbody tr")).to_contain_text("bspr")
    expect(page.locator("#map-name")).to_have_text("demo")
    expect(page.locator("#legend")).to_contain_text("10 places with a pose")
    assert painted_pixels(page, "map") > 100
    x, y = page.evaluate("""() => {  // the first place's pixel, in page coordinates
        const box = document.getElementById('map').getBoundingClientRect(), ratio = box.width / 800;
        const [px, py] = state.view.toPixel(state.trajectory.x[0], state.trajectory.y[0]);
        return [box.left + px * ratio, box.top + py * ratio];
    }""")
    page.mouse.move(x, y)
    expect(page.locator("#tooltip")).to_contain_text("session 00, frame")
    page.screenshot(path=SCREENSHOTS / "ui-map.png", full_page=True)


def test_a_chosen_scan_gets_five_ranked_places_and_poses_on_the_map(page):
    scan = page.data / "sequences" / "demo" / "01" / "velodyne" / "000005.bin"
    with page.expect_file_chooser() as chooser:  # by keyboard: Enter on the drop zone opens the file chooser
        page.locator("#drop").press("Enter")
    chooser.value.set_files(scan)
    expect(page.locator("#matches tbody tr")).to_have_count(5, timeout=60_000)
    expect(page.locator("#query-status")).to_contain_text("000005.bin")
    expect(page.locator("#poses")).to_contain_text(re.compile(
        r"^best pose, from registration against a retrieved place: verified \(green\) .*% likely within 2 m and 5 deg"))
    expect(page.locator("#poses")).to_contain_text("also map-free (orange)")
    best = page.evaluate("queryPoses()[0]")  # what the page drew as the best pose is the answer's
    assert best["best"] and best["source"] == "verified" and 0 <= best["confidence"] <= 1
    expect(page.locator("#timings")).to_contain_text("encode")
    ranks = page.locator("#matches tbody tr td:first-child").all_inner_texts()
    assert ranks == ["1", "2", "3", "4", "5"]
    assert painted_pixels(page, "scan-view") > 1000
    page.screenshot(path=SCREENSHOTS / "ui-query.png", full_page=True)


def test_a_scan_of_another_format_dropped_on_the_page_is_queried_and_drawn(page, tmp_path):
    scan = page.data / "sequences" / "demo" / "01" / "velodyne" / "000006.bin"
    buffer = io.BytesIO()
    np.save(buffer, np.fromfile(scan, np.float32).reshape(-1, 4)[:, :3])
    transfer = page.evaluate_handle("""(encoded) => {
        const bytes = Uint8Array.from(atob(encoded), (c) => c.charCodeAt(0));
        const transfer = new DataTransfer();
        transfer.items.add(new File([bytes], '000006.npy'));
        return transfer;
    }""", base64.b64encode(buffer.getvalue()).decode())
    page.dispatch_event("#drop", "drop", {"dataTransfer": transfer})
    expect(page.locator("#query-status")).to_contain_text("000006.npy", timeout=60_000)
    expect(page.locator("#matches tbody tr")).to_have_count(5)
    assert painted_pixels(page, "scan-view") > 1000


def test_a_file_that_is_no_scan_says_why(page, tmp_path):
    junk = tmp_path / "notes.txt"
    junk.write_text("not a scan")
    page.locator("#scan-file").set_input_files(junk)
    expect(page.locator("#query-status")).to_contain_text("the query failed: 400")
    expect(page.locator("#query-status")).to_have_class("error")


def test_an_evaluation_submitted_with_the_key_shows_its_progress_and_report(page):
    page.locator("#job-form button").click()  # without a key: the service's 401
    expect(page.locator("#jobs-status")).to_contain_text("the job was refused: 401")
    page.locator("#api-key").fill(KEY)
    page.locator("#api-key").press("Tab")  # the change event stores it for this session
    page.locator("#job-kind").select_option("evaluate")
    page.locator("#job-form button").click()
    expect(page.locator("#jobs-status")).to_contain_text("submitted")
    expect(page.locator("#jobs tbody tr").first).to_have_attribute("data-state", "succeeded", timeout=120_000)
    expect(page.locator("#report-summary")).to_contain_text("recall@1", timeout=30_000)
    expect(page.locator("#report-summary")).not_to_contain_text("object")
    expect(page.locator("#report-pr")).to_have_attribute("src", re.compile("^blob:"))
    page.wait_for_function("document.getElementById('report-pr').naturalWidth > 100")
    expect(page.locator("#outcome-legend")).to_contain_text("TP 10")  # the demo's 10 queries, all found
    assert painted_pixels(page, "outcomes") > 100
    page.screenshot(path=SCREENSHOTS / "ui-jobs.png", full_page=True)


def test_the_jobs_form_offers_adapt_which_says_why_it_refuses_the_demo_and_shows_a_result(page):
    page.locator("#api-key").fill(KEY)
    page.locator("#api-key").press("Tab")
    expect(page.locator("#job-kind option[value=adapt]")).to_have_count(1)
    page.locator("#job-kind").select_option("adapt")
    expect(page.locator("#job-params")).to_have_value(re.compile('"sequences"'))
    page.locator("#job-form button").click()
    expect(page.locator("#jobs-status")).to_contain_text("submitted")
    refused = page.locator("#jobs tbody tr").first  # the demo's 10 frames revisit nothing
    expect(refused).to_have_attribute("data-state", "failed", timeout=120_000)
    expect(refused).to_contain_text("too few revisit queries")
    page.evaluate("""() => showAdapt({id: "j1", result: {checkpoint: null, check_revisits: 8, ranking: "cosine",
        bundled: {recall_at_1: 0.75, max_f1: 0.8}, adapted: {recall_at_1: 0.5, max_f1: 0.6},
        reasons: ["scene 51 m across", "bundled weights kept: ..."],
        build_job: {encoder: "bspr", options: {}, rerank: false}}})""")
    expect(page.locator("#adapt-title")).to_have_text("adaptation j1: the bundled weights stay")
    expect(page.locator("#adapt-figures")).to_contain_text("bundled recall@1 75.0%, max-F1 0.800")
    expect(page.locator("#adapt-reasons li")).to_have_count(2)
    expect(page.locator("#adapt-use")).to_contain_text("rerank false")


def test_the_text_passes_axe_cores_contrast_check(page):
    page.add_script_tag(path=axe_script())
    result = page.evaluate("axe.run(document, {runOnly: ['color-contrast']})")
    assert result["passes"], "axe checked no text"
    assert not result["violations"], [node["html"] for rule in result["violations"] for node in rule["nodes"]]
