"""`evade info` and `evade replay` on a ROS 2 bag: the simulated sample drive dlc_manual_1g written
as the bag a car's recorder holds (Imu, NavSatFix + velocity, can_msgs/Frame for the vehicle and
test-rig buses, OxTS Ncom; tests/conftest.py write_ros2_bag) replays through the whole chain with
`--profile car.toml --dbc BUS=FILE` and gives navigation figures close to the evade-layout drive's.
What the bag loses: the time pulse (GNSS validity from arrival with the constant 0.18 s instead of
the measured 0.170..0.200 s), the receiver's heading of motion and its accuracy, satellite counts.
A bag without IMU data, and two Imu topics, are one error line each, exit 2, nothing written."""

from __future__ import annotations

import json

import pytest

from evade.runner import replay


@pytest.fixture(scope="module")
def car(tmp_path_factory, ros2_sample, ros2_bags):
    folder = tmp_path_factory.mktemp("ros2car")
    bag = ros2_bags.write(folder / "bag.mcap", ros2_sample)
    (folder / "car.toml").write_text(ros2_sample.profile_text)
    dbcs = []
    for bus in ("vehicle", "testrig"):
        (folder / f"{bus}.dbc").write_text(ros2_sample.dbc_text[bus])
        dbcs += ["--dbc", f"{bus}={folder / f'{bus}.dbc'}"]
    return folder, bag, dbcs


def test_info_shows_which_topic_feeds_which_table(car, evade):
    folder, bag, dbcs = car
    r = evade("info", bag, "--profile", folder / "car.toml", *dbcs)
    assert r.code == 0, r.err
    rows = {ln.split()[0]: ln for ln in r.out.splitlines() if ln.startswith("  /")}
    assert "sensor_msgs/msg/Imu" in rows["/imu/data"] and "-> imu " in rows["/imu/data"]
    assert "-> gnss_velocity" in rows["/gnss/fix_velocity"] and "-> can:vehicle" in rows["/can_rx/vehicle"]
    assert "-> reference" in rows["/ins/ncom"]
    doc = json.loads(evade("--json", "info", bag, *dbcs).out)
    assert {c["topic"]: c["feeds"] for c in doc["channels"]}["/gnss/fix"] == "gnss"
    r = evade("info", bag, *dbcs, "--set", 'channels.topics."/ins/ncom"=ignore')
    assert "(skipped: channels.topics)" in next(ln for ln in r.out.splitlines() if "/ins/ncom" in ln)
    assert "reference" not in r.out.split("tables:")[1].split("attachments:")[0]


@pytest.fixture(scope="module")
def layout_metrics(ros2_sample):
    """metrics of the evade-layout drive the bags were written from."""
    return replay(ros2_sample.path, report=False).metrics


@pytest.mark.parametrize("gnss", ["navsatfix", "navpvt"])
def test_replay_of_the_bag_matches_the_evade_layout_drive(car, evade, ros2_sample, ros2_bags, layout_metrics, gnss):
    folder, bag, dbcs = car
    if gnss == "navpvt":
        bag = ros2_bags.write(folder / "bag_pvt.mcap", ros2_sample, parts=("imu", "navpvt", "can", "ncom"))
    out = folder / f"run_{gnss}"
    r = evade("replay", bag, "--profile", folder / "car.toml", *dbcs, "-o", out, "--no-report")
    assert r.code == 0, r.err
    got = json.loads((out / "metrics.json").read_text())
    g, w = got["nav"], layout_metrics["nav"]
    assert g["reference"] == w["reference"] == "oxts"
    print(f"\n{gnss}: nav vs OxTS pos_hor rmse: bag {g['pos_hor']['rmse']:.4f} m, drive {w['pos_hor']['rmse']:.4f} m; "
          f"vel_hor rmse: bag {g['vel_hor']['rmse']:.4f}, drive {w['vel_hor']['rmse']:.4f} m/s; yaw rmse: bag "
          f"{g['yaw']['rmse']:.5f}, drive {w['yaw']['rmse']:.5f} rad; n {g['pos_hor']['n']} / {w['pos_hor']['n']}")
    assert g["pos_hor"]["n"] == w["pos_hor"]["n"]                  # the same manoeuvre window (test rig flag)
    # measured: pos_hor rmse 0.078 / 0.090 m, vel_hor 0.078 / 0.071 m/s, yaw 0.0021 / 0.0021 rad
    assert abs(g["pos_hor"]["rmse"] - w["pos_hor"]["rmse"]) < 0.03
    assert abs(g["vel_hor"]["rmse"] - w["vel_hor"]["rmse"]) < 0.02
    assert abs(g["yaw"]["rmse"] - w["yaw"]["rmse"]) < 0.0005
    assert got["drive"]["time_sync"]["mode"] == "constant delay"


def test_bag_without_imu_is_one_line_exit_2_nothing_written(tmp_path, ros2_sample, ros2_bags, evade):
    bag = ros2_bags.write(tmp_path / "noimu.mcap", ros2_sample, parts=("navsatfix", "ncom"))
    r = evade("replay", bag, "-o", tmp_path / "run")
    assert r.code == 2
    assert len(r.err_lines) == 1, r.err
    line = r.err_lines[0]
    assert f"{bag}: no IMU data, nothing replayed" in line and "/gnss/fix (gnss)" in line
    assert "sensor_msgs/msg/Imu" in line
    assert not (tmp_path / "run").exists()


def test_mapping_error_one_line_exit_2(tmp_path, ros2_sample, ros2_bags, evade):
    """A velocity topic mapped onto imu (which its type cannot give); two Imu topics: test_ros2_std."""
    bag = ros2_bags.write(tmp_path / "two.mcap", ros2_sample, parts=("imu", "navsatfix"),
                          topics={"vel": "/imu/data_raw"})
    r = evade("replay", bag, "-o", tmp_path / "run", "--set", 'channels.topics."/imu/data_raw"=imu')
    assert r.code == 2 and len(r.err_lines) == 1, r.err
    assert "geometry_msgs/msg/TwistWithCovarianceStamped, which evade can read as gnss_velocity or ignore" in r.err
    assert not (tmp_path / "run").exists()
