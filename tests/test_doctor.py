import json
import sys

import pytest
from typer.testing import CliRunner

from flows.cli import app
from veritas_core import doctor

runner = CliRunner()


@pytest.fixture(scope="module")
def doctor_report():
    """One real `veritas doctor --json` run (it imports torch and LeRobot and renders a frame: ~10 s)."""
    result = runner.invoke(app, ["doctor", "--json"])
    return result


def test_doctor_json_reports_every_check_and_exits_zero_here(doctor_report):
    assert doctor_report.exit_code == 0, doctor_report.output
    report = json.loads(doctor_report.stdout)
    assert report["ok"] is True
    names = [c["name"] for c in report["checks"]]
    assert names == list(doctor.CHECKS)
    for check in report["checks"]:
        assert check["status"] in {"ok", "warn"}, check
        assert check["detail"]


def test_render_check_produces_a_real_frame():
    from veritas_core.render_probe import render_probe_frames

    image, seconds = render_probe_frames(size=48, frames=2)
    assert image.shape == (48, 48, 3)
    # The red box, the grey floor and the black sky: a frame with structure, not a blank buffer.
    assert image.std() > 10
    assert (image[..., 0].astype(int) - image[..., 1]).max() > 100
    assert len(seconds) == 2


def test_unwritable_prefect_home_fails_with_a_fix(tmp_path, monkeypatch):
    blocker = tmp_path / "file"
    blocker.write_text("not a folder")
    monkeypatch.setenv("PREFECT_HOME", str(blocker / "prefect"))
    check = doctor.check_prefect_home()
    assert check.status == "fail"
    assert str(blocker) in check.detail
    assert "PREFECT_HOME" in check.fix


def test_wrong_python_fails(monkeypatch):
    monkeypatch.setattr(sys, "version_info", (3, 11, 7, "final", 0))
    check = doctor.check_python()
    assert check.status == "fail" and "3.12" in check.detail


def test_too_little_disk_fails(monkeypatch):
    monkeypatch.setattr(doctor.shutil, "disk_usage", lambda _: type("U", (), {"free": 1e9})())
    assert doctor.check_free_disk().status == "fail"


def test_a_crashing_check_is_reported_not_raised(monkeypatch):
    def boom():
        raise RuntimeError("no GL")

    monkeypatch.setitem(doctor.CHECKS, "mujoco_render", boom)
    [check] = doctor.run_checks(["mujoco_render"])
    assert check.status == "fail" and "no GL" in check.detail


def test_doctor_exits_nonzero_when_a_check_fails(monkeypatch):
    monkeypatch.setattr(doctor, "CHECKS", {"python": lambda: doctor.Check("python", "fail", "bad", "fix it")})
    result = runner.invoke(app, ["doctor", "--json"])
    assert result.exit_code == 1
    assert json.loads(result.stdout)["ok"] is False
