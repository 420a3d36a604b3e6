import re
import subprocess
import sys

import cantools
import pytest

from hil.wire.matrix import DEFAULT_DBC, SPECS, CanMatrix, MatrixError

DBC_TEXT = DEFAULT_DBC.read_text(encoding="ascii")


def test_dbc_is_ascii():
    DEFAULT_DBC.read_bytes().decode("ascii")


def test_dbc_loads_with_cantools_strict_checks():
    db = cantools.database.load_file(DEFAULT_DBC, strict=True)
    assert {m.name for m in db.messages} >= {spec.name for spec in SPECS}


def test_cantools_dump_works():
    out = subprocess.run(
        [sys.executable, "-m", "cantools", "dump", str(DEFAULT_DBC)], capture_output=True, text=True, check=True
    )
    for spec in SPECS:
        assert f"Name:           {spec.name}" in out.stdout


def test_every_message_has_a_cycle_time_a_data_id_and_e2e_header():
    matrix = CanMatrix()
    cycles = {name: entry.cycle_ns // 1_000_000 for name, entry in matrix.by_name.items()}
    assert cycles == {
        "EPS_CMD": 10, "CAM_LANE": 10, "IMU": 10, "VEH_SPEED": 20,
        "EPS_STATUS": 10, "LAT_REQUEST": 100, "CTRL_STATUS": 10, "CTRL_ADAPT": 100, "SIM_STEP": 10,
    }  # fmt: skip
    assert len({e.data_id for e in matrix.by_name.values()}) == len(SPECS)


def test_resolutions_are_fine_enough_for_the_papers_numbers():
    m = CanMatrix()
    scale = {sig.name: sig.scale for entry in m.by_name.values() for sig in entry.message.signals}
    assert scale["EPS_CMD_SteerAngleReq"] <= 1e-5
    assert scale["EPS_STATUS_SteerAngle"] <= 1e-5
    assert scale["CAM_LANE_LatOffsetLA"] <= 1e-3
    assert scale["CAM_LANE_HeadingErr"] <= 1e-4
    assert scale["IMU_YawRate"] <= 1e-4


def write_variant(tmp_path, old, new):
    assert old in DBC_TEXT
    path = tmp_path / "variant.dbc"
    path.write_text(DBC_TEXT.replace(old, new), encoding="ascii")
    return path


def test_missing_file_is_a_clear_error(tmp_path):
    with pytest.raises(MatrixError, match="no such file"):
        CanMatrix(tmp_path / "nope.dbc")


def test_unparseable_file_is_a_clear_error(tmp_path):
    path = tmp_path / "bad.dbc"
    path.write_text("BO_ this is not a dbc", encoding="ascii")
    with pytest.raises(MatrixError, match="cannot load the CAN matrix"):
        CanMatrix(path)


def test_missing_message_is_named(tmp_path):
    path = write_variant(tmp_path, "BO_ 304 IMU: 8 IMU", "BO_ 304 IMU_RENAMED: 8 IMU")
    with pytest.raises(MatrixError, match="message IMU is missing"):
        CanMatrix(path)


def test_missing_signal_is_named(tmp_path):
    path = write_variant(tmp_path, "SG_ IMU_YawRate :", "SG_ IMU_YawRateX :")
    with pytest.raises(MatrixError, match="message IMU has no signal IMU_YawRate"):
        CanMatrix(path)


def test_too_coarse_resolution_is_named(tmp_path):
    path = write_variant(
        tmp_path,
        "EPS_CMD_SteerAngleReq : 16|20@1- (1E-006,0) [-0.5|0.5]",
        "EPS_CMD_SteerAngleReq : 16|20@1- (0.0001,0) [-0.5|0.5]",
    )
    with pytest.raises(MatrixError, match=re.escape("EPS_CMD_SteerAngleReq has a resolution of 0.0001, needs 1e-05")):
        CanMatrix(path)


def test_misplaced_counter_is_named(tmp_path):
    path = write_variant(tmp_path, "SG_ IMU_Counter : 8|4@1+", "SG_ IMU_Counter : 48|4@1+")
    with pytest.raises(MatrixError, match="IMU_Counter must be the low nibble of byte 1"):
        CanMatrix(path)


def test_missing_data_id_is_named(tmp_path):
    path = write_variant(tmp_path, 'BA_ "E2EDataID" BO_ 320 4416;\n', "")
    with pytest.raises(MatrixError, match="VEH_SPEED has no E2EDataID"):
        CanMatrix(path)


def test_shared_data_id_is_refused(tmp_path):
    path = write_variant(tmp_path, 'BA_ "E2EDataID" BO_ 320 4416;', 'BA_ "E2EDataID" BO_ 320 4400;')
    with pytest.raises(MatrixError, match="its own E2EDataID"):
        CanMatrix(path)


def test_wrong_length_is_named(tmp_path):
    path = write_variant(tmp_path, "BO_ 320 VEH_SPEED: 8 VCU", "BO_ 320 VEH_SPEED: 4 VCU")
    with pytest.raises(MatrixError, match="VEH_SPEED must be a classic 8-byte frame"):
        CanMatrix(path)
