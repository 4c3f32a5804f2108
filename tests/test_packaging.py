"""The built wheel carries what a non-editable install needs: the sample log and the CLI.

The wheel is built offline from a copy of the package sources in tmp_path (the checkout is not
written to), then unpacked and imported from a folder outside the checkout.
"""

from __future__ import annotations

import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

from shared import REPO

from vo_mrcl.pipeline import SAMPLE_LOG

SAMPLE_IN_WHEEL = "vo_mrcl/data/sample_paper_static.mcap"
MCAP_MAGIC = b"\x89MCAP0\r\n"


def _build_wheel(tmp_path: Path) -> Path:
    src = tmp_path / "src"
    src.mkdir()
    for name in ("pyproject.toml", "README.md"):
        shutil.copy2(REPO / name, src / name)
    shutil.copytree(REPO / "vo_mrcl", src / "vo_mrcl",
                    ignore=shutil.ignore_patterns("__pycache__", "*.pyc"))
    out = tmp_path / "wheel"
    done = subprocess.run(
        [sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation",
         "--no-index", "-q", "-w", str(out), str(src)],
        capture_output=True, text=True, timeout=180)
    assert done.returncode == 0, done.stdout + done.stderr
    wheels = list(out.glob("vo_mrcl-*.whl"))
    assert len(wheels) == 1, wheels
    return wheels[0]


def test_wheel_holds_the_sample_and_the_installed_demo_finds_it(tmp_path: Path) -> None:
    wheel = _build_wheel(tmp_path)
    with zipfile.ZipFile(wheel) as z:
        names = set(z.namelist())
        assert SAMPLE_IN_WHEEL in names
        assert z.getinfo(SAMPLE_IN_WHEEL).file_size == SAMPLE_LOG.stat().st_size
        with z.open(SAMPLE_IN_WHEEL) as f:
            assert f.read(len(MCAP_MAGIC)) == MCAP_MAGIC
        assert {"vo_mrcl/convert/bag.py", "vo_mrcl/convert/mrclam.py"} <= names
        entry = next(n for n in names if n.endswith(".dist-info/entry_points.txt"))
        assert "vo-mrcl = vo_mrcl.cli:main" in z.read(entry).decode()
        z.extractall(tmp_path / "site")
    # Imported from the unpacked wheel in a folder with no checkout: the demo's log is there.
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    probe = ("import vo_mrcl.pipeline as p; "
             "print(p.SAMPLE_LOG.resolve(), p.SAMPLE_LOG.is_file(), p.__file__)")
    done = subprocess.run([sys.executable, "-c", probe], cwd=elsewhere,
                          env={"PYTHONPATH": str(tmp_path / "site")}, capture_output=True,
                          text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    sample, found, module = done.stdout.split()
    assert found == "True"
    assert Path(module).is_relative_to(tmp_path / "site")
    assert Path(sample) == (tmp_path / "site" / SAMPLE_IN_WHEEL).resolve()
