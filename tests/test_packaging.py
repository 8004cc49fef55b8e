import subprocess
import sys
import zipfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_the_wheel_holds_the_bundled_weights_and_building_it_warns_of_nothing(tmp_path):
    built = subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "--quiet",
                            str(ROOT), "-w", str(tmp_path)], capture_output=True, text=True, timeout=240)
    assert built.returncode == 0, built.stderr
    output = built.stdout + built.stderr
    assert "would be ignored" not in output and "BuildBackendWarning" not in output, output
    (wheel,) = tmp_path.glob("lidarplace-*.whl")
    names = set(zipfile.ZipFile(wheel).namelist())
    bundled = {"bspr": ("model.safetensors", "config.json"), "logpr": ("model.safetensors", "config.json"),
               "pose-demo": ("model.safetensors", "scr.json")}
    for folder, files in bundled.items():
        for file in files:
            assert f"lidarplace/models/weights/{folder}/{file}" in names
    assert {f"lidarplace/service/ui/{file}" for file in ("index.html", "app.js", "style.css")} <= names
