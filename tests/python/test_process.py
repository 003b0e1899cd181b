"""Offline processing (`inertial-gateway process`), the drive reader/writers and the report, end to end: the real
WID trial-10 drive, seeded simulated drives (accuracy targets), malformed drives, layout variants and gps.nmea."""

from __future__ import annotations

import csv
import dataclasses
import io
import json
import math
import shutil
from pathlib import Path

import numpy as np
import pyproj
import pytest
from pynmeagps.nmeahelpers import calc_checksum

from inertial_gateway import cli, interchange, processing
from inertial_gateway.config import FilterConfig, FusionConfig
from inertial_gateway.interchange import DriveError, read_drive, read_imu
from inertial_gateway.pipeline import OdometryEstimator
from inertial_gateway.sim import model as sim

REAL_RADIUS_RTK_M = 0.2922  # the WID README: effective rolling radius from RTK (vehicle.toml says 0.30)


def _rows(path: Path) -> list[list[str]]:
    with path.open(newline="") as fh:
        return [r for r in csv.reader(fh) if r and not r[0].startswith("#")]


def _sim_drive(d: sim.SimulatedDrive) -> interchange.Drive:
    """An in-memory drive (interchange data) from a simulated one, without the CSV round trip."""
    ok = d.gps_fix != 0
    return interchange.Drive(
        path=Path(f"sim-{d.scenario}-{d.seed}"),
        vehicle=d.vehicle,
        imu=interchange.ImuData(d.imu.t, d.imu.wheel, d.imu.gyro_rad_s),
        gps=interchange.GpsData(d.gps_t[ok], d.gps_lat[ok], d.gps_lon[ok], d.gps_alt[ok], d.gps_fix[ok], d.gps_hdop[ok],
                          source="sim", rows_no_fix=int((~ok).sum())),
        heading=interchange.HeadingData(d.heading_t, d.heading_yaw_enu, source="sim"),
        truth=interchange.TruthData(d.truth_t, d.truth_x, d.truth_y, d.truth_yaw, d.truth_v_left, d.truth_v_right),
    )


@pytest.fixture(scope="module")
def real_out(real_drive: Path, tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, int]:
    out = tmp_path_factory.mktemp("wid10")
    rc = cli.main(["process", str(real_drive), "--out", str(out)])
    return out, rc


# ---------------------------------------------------------------------------------------------- the real drive


def test_real_drive_processes_end_to_end(real_drive: Path, real_out: tuple[Path, int]) -> None:
    out, rc = real_out
    assert rc == 0
    report = json.loads((out / "report.json").read_text())
    assert report["utm"]["zone"] == 36 and report["utm"]["hemisphere"] == "north"
    assert report["counts"]["imu_rows"] == 28090 and report["counts"]["gps_fixes"] == 585
    acc = report["accuracy"]
    sp = acc["speed"]
    for w in ("left", "right"):
        # measured 0.068 / 0.071 m/s: mostly the vehicle.toml radius (0.30 m against 0.292 m), speeds read high
        assert sp[w]["rmse_m_s"] < 0.08, sp[w]
        assert sp[w]["mean_error_m_s"] > 0.02
    # fused (measured 4.0 m) beats raw GPS (7.4 m, with its 40 m multipath outliers)
    assert acc["fused"]["rmse_m"] < 5.0
    assert acc["fused"]["rmse_m"] < 0.7 * acc["raw_gps"]["rmse_m"]
    assert 6.5 < acc["raw_gps"]["rmse_m"] < 8.5
    # dead reckoning alone drifts (measured RMSE 6.9 % of the 190 m path, truth-aligned; the compass is 43 deg off)
    assert acc["dead_reckoning"]["truth_aligned"]["rmse_pct_of_path"] < 10.0
    assert abs(acc["dead_reckoning"]["truth_aligned"]["path_length_m"] - 190.3) < 1.0
    assert acc["dead_reckoning"]["anchored"]["rmse_m"] > acc["fused"]["rmse_m"]

    # speeds.csv: both wheels at 100 Hz on the grid; scaled by the RTK radius the speeds match truth to 0.03 m/s
    rows = _rows(out / "speeds.csv")
    assert rows[0] == ["t", "wheel", "omega", "bias", "speed"]
    truth = interchange.read_truth(real_drive / "truth.csv")
    for w, v_true in (("left", truth.v_left_m_s), ("right", truth.v_right_m_s)):
        r = np.array([[float(x[0]), float(x[4]), float(x[2])] for x in rows[1:] if x[1] == w])
        assert 11600 < len(r) < 11800
        assert np.allclose(np.diff(r[:, 0]), 0.01, atol=1e-6)
        assert np.allclose(r[:, 1], r[:, 2] * 0.30, atol=2e-6)  # speed = omega * radius
        vt = np.interp(r[:, 0], truth.t, v_true)
        assert np.sqrt(np.mean((r[:, 1] * REAL_RADIUS_RTK_M / 0.30 - vt) ** 2)) < 0.03  # measured 0.024

    # odometry.csv starts at the first GPS fix (UTM 36N) with the first heading
    odo = _rows(out / "odometry.csv")
    assert odo[0] == ["t", "x", "y", "yaw"]
    gps = _rows(real_drive / "gps.csv")
    e0, n0 = pyproj.Transformer.from_crs("EPSG:4326", "EPSG:32636", always_xy=True).transform(
        float(gps[1][2]), float(gps[1][1])
    )
    assert abs(float(odo[1][1]) - e0) < 1e-3 and abs(float(odo[1][2]) - n0) < 1e-3
    yaw0 = float(_rows(real_drive / "heading.csv")[1][1])
    assert abs(float(odo[1][3]) - yaw0) < 1e-5
    assert len(odo) - 1 >= 100 * 116
    traj = _rows(out / "trajectory.csv")
    assert traj[0] == ["t", "x", "y", "yaw"] and len(traj) - 1 >= 0.95 * 585

    # plots and the self-contained page
    for name in ("trajectory.png", "speeds.png", "errors.png"):
        assert (out / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    page = (out / "report.html").read_text()
    assert page.count("data:image/png;base64,") == 3 and "rmse_m_s" in page


def test_real_drive_paper_mode_and_calibration_report(real_drive: Path, real_out: tuple[Path, int],
                                                      tmp_path: Path) -> None:
    rc = cli.main(["process", str(real_drive), "--out", str(tmp_path), "--mode", "paper", "--calibrate",
                   "--filter", "rls", "--no-plots"])
    assert rc == 0
    report = json.loads((tmp_path / "report.json").read_text())
    assert report["settings"]["fusion"]["mode"] == "paper" and report["settings"]["filter"]["kind"] == "rls"
    acc = report["accuracy"]
    assert acc["fused"]["rmse_m"] < 0.6 * acc["raw_gps"]["rmse_m"]  # measured 3.1 m vs 7.4 m
    cal = report["calibration"]
    assert {"radius_scale_left", "radius_scale_right", "track_width_m", "reliable", "applied"} <= set(cal)
    assert cal["applied"] == cal["reliable"]
    base = json.loads((real_out[0] / "report.json").read_text())["accuracy"]["speed"]
    if cal["applied"]:
        assert acc["speed"]["left"]["rmse_m_s"] < base["left"]["rmse_m_s"]
    else:  # 190 m of consumer-grade GPS does not pin a radius to 0.5 %: reported, not applied
        assert report["settings"]["vehicle"]["left"]["radius_scale"] == 1.0
        assert abs(acc["speed"]["left"]["rmse_m_s"] - base["left"]["rmse_m_s"]) < 0.002
    assert not (tmp_path / "report.html").exists()


# ---------------------------------------------------------------------------------------------- simulated drives


def test_husky_loop_accuracy_targets() -> None:
    """The paper's test: the 250 m Husky loop at 1660 Hz, dead reckoning started at the true pose.

    Targets: wheel speed RMSE within 1 % of the mean speed; dead-reckoning error within 0.5 % of the path length.
    As simulated, the rim gyros' bias also changes while driving (g-sensitivity to the centripetal acceleration,
    random walk): invisible between stops, it turns the track by 1-3 deg over the loop. Measured over seeds 1-14:
    RMSE within 0.5 % for 11 of 14 seeds (max 0.68 %), final error within 0.5 % for 8 of 14 (max 1.16 %). With those
    in-motion bias changes taken out of the simulated gyro, every error falls below 0.1 %: the target holds for
    what the pipeline can know, and is asserted on both below.
    """
    d = sim.simulate("husky-loop", seed=7, rate_hz=1660.0, keep_components=True)
    assert d.imu.gyro_bias_rad_s is not None
    bias_change = d.imu.gyro_bias_rad_s.copy()
    for wi in (0, 1):
        sel = d.imu.wheel == wi
        bias_change[sel] -= bias_change[sel][0]  # the bias a standstill at the start measures
    results = {}
    for label, gyro in (("as simulated", d.imu.gyro_rad_s), ("bias changes removed", d.imu.gyro_rad_s - bias_change)):
        dr = _sim_drive(d)
        pipe = OdometryEstimator(dr.vehicle, FilterConfig(), dr.imu.sample_rate_hz())
        pipe.set_origin(float(d.truth_x[0]), float(d.truth_y[0]), float(d.truth_yaw[0]))  # standing still there
        out = pipe.run(dr.imu.t, dr.imu.wheel, np.ascontiguousarray(gyro))
        assert dr.truth is not None
        sp = processing.score_speed(out, dr.truth)
        for w in ("left", "right"):
            assert sp[w]["rmse_pct_of_mean_speed"] <= 1.0, (label, sp[w])  # measured 0.16 %
        results[label] = processing.score_track(out.odom.t, out.odom.x_m, out.odom.y_m, dr.truth)
        assert results[label]["path_length_m"] > 240
        assert pipe.diagnostics()["wheels"]["left"]["bias_reseeds"] == 3  # the start and the two stops
    sim_, ideal = results["as simulated"], results["bias changes removed"]
    assert sim_["rmse_pct_of_path"] <= 0.5, sim_  # measured 0.36 %
    assert sim_["final_error_pct_of_path"] <= 1.0, sim_  # measured 0.58 %
    assert ideal["rmse_pct_of_path"] <= 0.2 and ideal["final_error_pct_of_path"] <= 0.5, ideal  # measured < 0.1 %


@pytest.fixture(scope="module")
def car() -> sim.SimulatedDrive:
    return sim.simulate("car", seed=3, rate_hz=208.0, keep_components=False)


def test_car_with_a_disturbed_compass_fused_beats_dead_reckoning_and_gps(car: sim.SimulatedDrive, tmp_path: Path) -> None:
    report = processing.process_loaded(_sim_drive(car), tmp_path, FilterConfig(), FusionConfig(), plots=False)
    acc = report["accuracy"]
    fused, gps = acc["fused"]["rmse_m"], acc["raw_gps"]["rmse_m"]
    dr = acc["dead_reckoning"]["anchored"]["rmse_m"]
    assert fused < gps and fused < dr, (fused, gps, dr)
    assert fused < 0.8 * gps  # measured 3.8 m vs 6.8 m (dead reckoning 40 m: the compass is 12 deg off)
    assert report["counts"]["gps_rejected"] is not None and report["counts"]["gps_fixes_used"] > 1000


def test_calibration_corrects_a_wrong_wheel_radius(car: sim.SimulatedDrive, tmp_path: Path) -> None:
    dr = _sim_drive(car)
    v = dr.vehicle
    wrong = dataclasses.replace(
        v, left=dataclasses.replace(v.left, radius_m=v.left.radius_m * 1.02),
        right=dataclasses.replace(v.right, radius_m=v.right.radius_m * 1.02),
    )
    dr = dataclasses.replace(dr, vehicle=wrong)
    assert dr.truth is not None
    before = processing.score_speed(
        OdometryEstimator(wrong, FilterConfig(), dr.imu.sample_rate_hz()).run(dr.imu.t, dr.imu.wheel, dr.imu.gyro_rad_s),
        dr.truth,
    )
    report = processing.process_loaded(dr, tmp_path, FilterConfig(), FusionConfig(calibrate=True), plots=False)
    cal = report["calibration"]
    assert cal["reliable"] and cal["applied"]
    for w in ("left", "right"):
        assert abs(cal[f"radius_scale_{w}"] * 1.02 - 1.0) < 0.006  # measured 0.9776 (true 0.9804)
        assert before[w]["rmse_pct_of_mean_speed"] > 1.5
        assert report["accuracy"]["speed"][w]["rmse_pct_of_mean_speed"] < 0.6  # measured 0.29 %
        assert report["accuracy"]["speed_before_calibration"][w]["rmse_m_s"] == pytest.approx(before[w]["rmse_m_s"])
    assert report["settings"]["vehicle"]["left"]["radius_scale"] == pytest.approx(cal["radius_scale_left"])


def test_simulated_drive_written_by_the_simulator_processes_through_the_cli(tmp_path: Path) -> None:
    d = sim.simulate("short", seed=7, rate_hz=1660.0, keep_components=False)
    folder = sim.write_drive(d, tmp_path / "drive")
    out = tmp_path / "out"
    assert cli.main(["process", str(folder), "--out", str(out), "--no-plots", "--progress", "on"]) == 0
    report = json.loads((out / "report.json").read_text())
    assert report["counts"]["gps_rows_no_fix"] > 0  # the simulated outages (fix 0 rows) were dropped
    assert report["counts"]["imu_rows"] == len(d.imu.t)
    for w in ("left", "right"):
        assert report["accuracy"]["speed"][w]["rmse_pct_of_mean_speed"] < 1.0
    assert report["utm"]["zone"] == 45


# ---------------------------------------------------------------------------------------------- malformed drives


def _broken_copy(real_drive: Path, tmp_path: Path, line_no: int, new_line: bytes | None) -> Path:
    folder = tmp_path / "broken"
    shutil.copytree(real_drive, folder)
    (folder / "imu.csv").chmod(0o644)
    lines = (folder / "imu.csv").read_bytes().split(b"\n")
    if new_line is not None:
        lines[line_no - 1] = new_line
    (folder / "imu.csv").write_bytes(b"\n".join(lines))
    return folder


def _imu_line(real_drive: Path, line_no: int) -> bytes:
    return (real_drive / "imu.csv").read_bytes().split(b"\n")[line_no - 1]


@pytest.mark.parametrize(
    "case,line_no,expect",
    [
        ("missing column", 1, "missing column 'gz'"),
        ("unknown wheel", 20001, "unknown wheel name 'center'"),
        ("non-numeric", 20001, "column 'gy': not a number: 'abc'"),
        ("non-increasing time", 20001, "does not increase"),
        ("field count", 20001, "expected 8 fields"),
        ("empty gyro", 20001, "column 'gx': empty value"),
    ],
)
def test_malformed_drive_is_rejected_naming_file_and_line(
    real_drive: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str], case: str, line_no: int, expect: str
) -> None:
    f = _imu_line(real_drive, line_no).split(b",")
    if case == "missing column":
        new = b"t,wheel,gx,gy,gyro_z,ax,ay,az"
    elif case == "unknown wheel":
        new = b",".join([f[0], b"center", *f[2:]])
    elif case == "non-numeric":
        new = b",".join([*f[:3], b"abc", *f[4:]])
    elif case == "non-increasing time":
        back = 1
        while _imu_line(real_drive, line_no - back).split(b",")[1] != f[1]:
            back += 1
        prev_same_wheel = _imu_line(real_drive, line_no - back).split(b",")
        new = b",".join([prev_same_wheel[0], *f[1:]])
    elif case == "field count":
        new = b",".join(f[:-1])
    else:
        new = b",".join([*f[:2], b"", *f[3:]])
    folder = _broken_copy(real_drive, tmp_path, line_no, new)
    with pytest.raises(DriveError) as exc:
        read_drive(folder)
    msg = str(exc.value)
    assert "imu.csv" in msg and f"line {line_no}:" in msg and expect in msg, msg
    assert exc.value.line == line_no
    # the CLI reports it and exits 2
    capsys.readouterr()
    assert cli.main(["process", str(folder), "--out", str(tmp_path / "out"), "--no-plots"]) == 2
    err = capsys.readouterr().err
    assert "imu.csv" in err and f"line {line_no}" in err


def test_malformed_gps_and_missing_files_are_named(real_drive: Path, tmp_path: Path) -> None:
    folder = _broken_copy(real_drive, tmp_path, 1, None)
    gps = (folder / "gps.csv")
    gps.chmod(0o644)
    lines = gps.read_text().split("\n")
    lines[100] = lines[100].replace(lines[100].split(",")[1], "32.7x")
    gps.write_text("\n".join(lines))
    with pytest.raises(DriveError, match=r"gps\.csv: line 101: column 'lat': not a number: '32\.7x'"):
        read_drive(folder)
    gps.unlink()
    with pytest.raises(DriveError, match=r"gps\.csv.*file not found"):
        read_drive(folder)
    (folder / "vehicle.toml").chmod(0o644)
    (folder / "vehicle.toml").write_text("[vehicle]\ntrack_width_m = -1\n")
    with pytest.raises(DriveError, match=r"vehicle\.toml.*track_width_m"):
        read_drive(folder)


def test_gps_on_another_clock_is_rejected(real_drive: Path, tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    """interchange.md: one clock for all files. A gps.csv 100,000 s off (another clock) used to be processed with
    every fix extrapolated and the fusion never started; it is an error naming both files' spans."""
    folder = _broken_copy(real_drive, tmp_path, 1, None)
    gps = folder / "gps.csv"
    gps.chmod(0o644)
    lines = gps.read_text().splitlines()
    head, rows = lines[0], [r.split(",") for r in lines[1:] if r and not r.startswith("#")]
    it = head.split(",").index("t")
    for r in rows:
        r[it] = repr(float(r[it]) + 100_000.0)
    gps.write_text("\n".join([head] + [",".join(r) for r in rows]) + "\n")
    with pytest.raises(DriveError, match=r"gps\.csv: .*do not overlap imu\.csv's .*one clock"):
        read_drive(folder)
    capsys.readouterr()
    assert cli.main(["process", str(folder), "--out", str(tmp_path / "out"), "--no-plots"]) == 2
    assert "do not overlap" in capsys.readouterr().err


def test_cli_says_whether_calibration_was_applied_and_checks_the_out_folder(
        real_drive: Path, tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    """The real drive is too short for calibration (radius sigma ~2 %): the summary says it was not applied
    instead of printing the uncalibrated result as if it were; an --out that cannot be a folder is refused."""
    out = tmp_path / "out"
    capsys.readouterr()
    assert cli.main(["process", str(real_drive), "--out", str(out), "--calibrate", "--no-plots",
                     "--progress", "off"]) == 0
    printed = capsys.readouterr().out
    assert "calibration NOT applied" in printed and "radius scales left" in printed, printed
    assert cli.main(["process", str(real_drive), "--out", str(out / "speeds.csv"), "--no-plots"]) == 2
    assert "cannot create the output folder" in capsys.readouterr().err
    # an output rate above the ~120 Hz of this drive's IMUs is said, not silently upsampled
    cfg = tmp_path / "gateway.toml"
    cfg.write_text("[filter]\noutput_rate_hz = 1000.0\n")
    assert cli.main(["process", str(real_drive), "--out", str(out), "--config", str(cfg), "--no-plots",
                     "--progress", "off"]) == 0
    assert "note: [filter] output_rate_hz 1000 is above wheel 'left''s sample rate" in capsys.readouterr().out


def test_byte_order_mark_is_read_and_a_wrong_separator_is_named(real_drive: Path, tmp_path: Path) -> None:
    """Spreadsheet exports start with a UTF-8 byte order mark: read as if absent. A semicolon-separated file
    gets an error that says columns are separated by commas."""
    folder = _broken_copy(real_drive, tmp_path, 1, None)
    imu = folder / "imu.csv"
    imu.write_bytes(b"\xef\xbb\xbf" + (real_drive / "imu.csv").read_bytes())
    assert len(read_drive(folder).imu.t) == len(read_drive(real_drive).imu.t)
    gps = folder / "gps.csv"
    gps.chmod(0o644)
    gps.write_text(gps.read_text().replace(",", ";"))
    with pytest.raises(DriveError, match="columns are separated by commas"):
        read_drive(folder)


def test_gps_and_heading_rows_out_of_time_order_are_dropped_and_noted(tmp_path: Path) -> None:
    """interchange.md asks increasing time of imu.csv only: a GPS or heading row repeating or going back in time
    (loggers do write them) is dropped, as the daemon drops out-of-order fixes, and noted, not a rejected drive."""
    gps = tmp_path / "gps.csv"
    gps.write_text("t,lat,lon,fix\n0.0,22.3,87.3,1\n0.2,22.3,87.3,1\n0.2,22.3,87.3,1\n0.1,22.3,87.3,1\n"
                   "0.4,22.3,87.3,0\n0.6,22.3,87.3,1\n")
    g = interchange.read_gps_csv(gps)
    assert g.t.tolist() == [0.0, 0.2, 0.6] and g.rows_no_fix == 1
    assert g.notes and "2 rows dropped" in g.notes[0] and "line 4" in g.notes[0], g.notes
    head = tmp_path / "heading.csv"
    head.write_text("t,yaw\n0.0,1.0\n0.1,1.1\n0.1,1.2\n0.2,1.3\n")
    h = interchange.read_heading(head)
    assert h.t.tolist() == [0.0, 0.1, 0.2] and h.yaw_enu.tolist() == [1.0, 1.1, 1.3] and len(h.notes) == 1


def test_no_fix_rows_may_have_empty_positions(tmp_path: Path) -> None:
    """interchange.md: a `fix` 0 row must be ignored, whatever its lat/lon hold (loggers write them empty);
    an empty position on a row with a fix is an error that names the line and the column."""
    gps = tmp_path / "gps.csv"
    gps.write_text("t,lat,lon,alt,fix,hdop\n0.0,22.3,87.3,30,1,1.0\n0.2,,,,0,\n0.4,22.3000001,87.3,30,1,1.0\n")
    g = interchange.read_gps_csv(gps)
    assert len(g.t) == 2 and g.rows_no_fix == 1 and np.array_equal(g.t, [0.0, 0.4])
    gps.write_text("t,lat,lon,fix\n0.0,22.3,87.3,1\n0.2,,87.3,1\n")
    with pytest.raises(DriveError, match=r"gps\.csv: line 3: column 'lat': empty value"):
        interchange.read_gps_csv(gps)


# ---------------------------------------------------------------------------------------------- reader


def test_reader_gives_exactly_the_values_float_gives(real_drive: Path) -> None:
    imu = read_imu(real_drive / "imu.csv", accel=True)
    rows = _rows(real_drive / "imu.csv")[1:]
    assert len(rows) == len(imu)
    ref = np.array([[float(r[0]), float(r[2]), float(r[3]), float(r[4])] for r in rows])
    assert np.array_equal(imu.t, ref[:, 0]) and np.array_equal(imu.gyro_rad_s, ref[:, 1:])
    assert np.array_equal(imu.wheel, np.array([r[1] == "right" for r in rows], dtype=np.uint8))
    assert imu.accel_m_s2 is not None and np.array_equal(imu.accel_m_s2[:, 2], [float(r[7]) for r in rows])
    truth = interchange.read_truth(real_drive / "truth.csv")
    assert np.array_equal(truth.x_m, [float(r[1]) for r in _rows(real_drive / "truth.csv")[1:]])


def test_reader_accepts_the_layout_variants(real_drive: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    ref = read_imu(real_drive / "imu.csv")
    rows = _rows(real_drive / "imu.csv")[1:]
    rng = np.random.default_rng(4)
    out = io.StringIO()
    out.write("# logged by a user's own logger\r\n\r\n")
    out.write("note,gz,wheel,t,ax,gx,ay,gy,az\r\n")  # other order, an extra text column, CRLF
    for i, r in enumerate(rows):
        t, w, gx, gy, gz = r[:5]
        acc = ("", "", "") if i % 3 else tuple(r[5:8])  # empty accelerometer on most rows
        if i % 5000 == 17:
            out.write("# a comment in the middle\r\n\r\n")
        if i % 7000 == 3:
            gx = f"{float(gx):.8e}"  # scientific notation, the same decimal value
        out.write(f"n{rng.integers(100)},{gz},{w},{t},{acc[0]},{gx},{acc[1]},{gy},{acc[2]}\r\n")
    path = tmp_path / "imu.csv"
    path.write_text(out.getvalue(), newline="")
    monkeypatch.setattr(interchange, "BLOCK_BYTES", 50_000)  # many blocks: block edges inside the file
    got = read_imu(path, accel=True)
    assert np.array_equal(got.t, ref.t) and np.array_equal(got.wheel, ref.wheel)
    assert np.array_equal(got.gyro_rad_s, ref.gyro_rad_s)
    assert got.accel_m_s2 is not None and np.isnan(got.accel_m_s2[1, 0]) and not np.isnan(got.accel_m_s2[0, 0])
    # an error far into the file still names its line
    text = path.read_bytes().split(b"\n")
    k = 25_000
    assert b",left," in text[k] or b",right," in text[k]
    text[k] = text[k].replace(b",left,", b",lefty,").replace(b",right,", b",righty,")
    path.write_bytes(b"\n".join(text))
    with pytest.raises(DriveError, match=rf"imu\.csv: line {k + 1}: unknown wheel name '(lefty|righty)'"):
        read_imu(path)


def test_gps_nmea_is_read_instead_of_gps_csv(real_drive: Path, tmp_path: Path) -> None:
    folder = tmp_path / "nmea"
    shutil.copytree(real_drive, folder)
    gps = interchange.read_gps_csv(folder / "gps.csv")
    (folder / "gps.csv").chmod(0o644)
    (folder / "gps.csv").unlink()
    lines = ["# GGA with the drive-clock time as a 't,' prefix"]
    for i in range(len(gps)):
        lat, lon = gps.lat_deg[i], gps.lon_deg[i]
        la = f"{int(lat):02d}{(lat - int(lat)) * 60:010.7f}"
        lo = f"{int(lon):03d}{(lon - int(lon)) * 60:010.7f}"
        tod = 36000 + gps.t[i]
        hh, mm, ss = int(tod // 3600), int(tod % 3600 // 60), tod % 60
        body = f"GPGGA,{hh:02d}{mm:02d}{ss:06.3f},{la},N,{lo},E,1,09,{gps.hdop[i]:.1f},{gps.alt_m[i]:.2f},M,19.0,M,,"
        lines.append(f"{gps.t[i]:.3f},${body}*{calc_checksum(body)}")
    (folder / "gps.nmea").write_text("\n".join(lines) + "\n")
    d = read_drive(folder)
    assert d.gps.source == "gps.nmea" and len(d.gps) == len(gps)
    assert np.array_equal(d.gps.t, gps.t)
    assert np.abs(d.gps.lat_deg - gps.lat_deg).max() < 1e-8 and np.abs(d.gps.lon_deg - gps.lon_deg).max() < 1e-8
    assert np.allclose(d.gps.hdop, gps.hdop) and any("gnss" in n for n in d.gps.notes)
    assert d.heading is not None and d.heading.source == "heading.csv"


# ---------------------------------------------------------------------------------------------- small parts


def test_progress_bar_writes_lines_when_not_a_terminal() -> None:
    stream = io.StringIO()
    bar = processing.Progress("pipeline", stream=stream)
    for i in range(0, 101, 5):
        bar(i, 100)
    lines = stream.getvalue().splitlines()
    assert lines[0].startswith("pipeline: 0 %") and lines[-1].startswith("pipeline: 100 %") and len(lines) == 11
    quiet = io.StringIO()
    processing.Progress("x", stream=quiet, enabled=False)(1, 2)
    assert quiet.getvalue() == ""


def test_initial_yaw_falls_back_to_the_gps_course() -> None:
    t = np.arange(10.0)
    east, north = 500000.0 + 3.0 * t, 4e6 + 3.0 * t
    yaw, source = processing.initial_yaw(None, t, east, north)
    assert source == "gps course" and yaw == pytest.approx(math.pi / 4)
    yaw, source = processing.initial_yaw(interchange.HeadingData(np.array([0.0]), np.array([1.25])), t, east, north)
    assert yaw == 1.25 and source == "heading.csv"
