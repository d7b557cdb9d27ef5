import json
import tomllib

import pytest
from hypothesis import given
from hypothesis import strategies as st

from flexflip_cli.errors import ProfileError
from flexflip_cli.profile import load_profile, parse_profile
from helpers import MOCK_PROFILE, PAPER_PROFILE


def raw(path=MOCK_PROFILE):
    return tomllib.loads(path.read_text())


def test_builtin_mock_is_the_shipped_file():
    assert load_profile().data == load_profile(MOCK_PROFILE).data


def test_paper_profile_has_the_papers_rig():
    p = load_profile(PAPER_PROFILE)
    assert p.pressures.p1_mpa == 0.15 and p.pressures.p2_mpa == 0.30
    assert p.section("strip")["length_mm"] == 295 and p.section("strip")["gsm"] == 80
    assert p.devices["arm"] == "ur_rtde" and not p.is_mock
    dry = p.as_dry_run()
    assert dry.is_mock and dry.dry_run and dry.section("safety") == p.section("safety")


@pytest.mark.parametrize(
    "edit, key",
    [
        (lambda d: d["arm"].update(speeed_mm_s=1.0), "arm.speeed_mm_s"),
        (lambda d: d.update(colour="red"), "profile.colour"),
        (lambda d: d["arm"].update(speed_mm_s="fast"), "arm.speed_mm_s"),
        (lambda d: d["regulators"].update(p2_mpa=0.6), "regulators.p2_mpa"),
        (lambda d: d["regulators"].update(max_mpa=0.7), "regulators.max_mpa"),
        (lambda d: d["regulators"].update(p1_mpa=-0.1), "regulators.p1_mpa"),
        (lambda d: d["safety"].update(workspace_min_mm=[1000.0, 0.0, 0.0]), "safety.workspace_min_mm"),
        (lambda d: d["timing"].update(flex_s=-1.0), "timing.flex_s"),
        (lambda d: d["devices"].update(arm="kuka"), "devices.arm"),
        (lambda d: d["surrogate"].update(peak_success=1.5), "surrogate.peak_success"),
        (lambda d: d["faults"].update(tag_lost=2.0), "faults.tag_lost"),
        (lambda d: d.pop("safety"), "profile.safety"),
    ],
)
def test_errors_name_the_key(edit, key):
    d = raw()
    edit(d)
    with pytest.raises(ProfileError) as err:
        parse_profile(d)
    assert str(err.value).startswith(key)


def test_malformed_and_missing(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text("name = 'x'\n[arm\n")
    with pytest.raises(ProfileError, match="malformed TOML"):
        load_profile(bad)
    with pytest.raises(ProfileError, match="not found"):
        load_profile(tmp_path / "nope.toml")


@given(st.floats(-1200, 1200), st.floats(-1200, 1200), st.floats(-200, 800))
def test_the_profile_and_the_arm_check_a_pose_against_the_same_limits(x, y, z):
    from flexflip_cli.backends.real import safety_config
    from flexflip_cli.backends.ur import check_pose_limits
    from flexflip_cli.geometry import Pose

    prof = load_profile(PAPER_PROFILE)
    pose = Pose((x, y, z))
    assert prof.pose_violations(pose, "target") == [f"target: {p}" for p in check_pose_limits(pose, safety_config(prof))]


@pytest.mark.parametrize("path", [MOCK_PROFILE, PAPER_PROFILE])
def test_a_profile_as_a_manifest_stores_it_loads_back_the_same(path):
    from flexflip_cli.profile import profile_from_manifest

    prof = load_profile(path)
    again = profile_from_manifest(json.loads(json.dumps(prof.data)), "manifest", False)
    assert again.data == json.loads(json.dumps(prof.data))


def test_the_arm_and_safety_tables_have_one_set_of_defaults():
    """Keys left out of [arm] and [safety] mean the same to the profile and to the real arm."""
    from flexflip_cli.backends.hw_config import ArmConfig, SafetyConfig
    from flexflip_cli.backends.real import arm_config, safety_config

    raw = tomllib.loads(PAPER_PROFILE.read_text())
    arm = {k: v for k, v in raw["arm"].items() if k in ("host", "observe_pose")}
    safety = {k: v for k, v in raw["safety"].items() if k in ("workspace_min_mm", "workspace_max_mm", "min_tcp_height_mm")}
    prof = parse_profile({**raw, "arm": arm, "safety": safety})
    assert arm_config(prof) == ArmConfig.from_mapping({"host": arm["host"]})
    assert safety_config(prof) == SafetyConfig.from_mapping(safety)
    assert arm_config(prof).rtde_frequency_hz is None  # ur_rtde chooses, as the example table says


def _refusal(build) -> str | None:
    try:
        build()
    except ProfileError as exc:
        return str(exc)
    return None


@given(st.sampled_from(["connect_timeout_s", "speed_mm_s", "accel_mm_s2", "approach_speed_mm_s", "rtde_frequency_hz",
                        "payload_kg"]),
       st.floats(-10.0, 6000.0))
def test_the_profile_and_the_real_arm_refuse_the_same_arm_values_in_the_same_words(key, value):
    """One schema for [arm]: what the real arm's settings refuse, every profile refuses (mock
    ones too), with the same message; what they accept, the profile accepts."""
    from flexflip_cli.backends.hw_config import ArmConfig

    d = raw(PAPER_PROFILE)
    d["safety"]["max_speed_mm_s"] = 1e9  # the profile's own speed cap is not the arm's bound
    d["arm"][key] = value
    arm = _refusal(lambda: ArmConfig.from_mapping({"host": "h", key: value}))
    for devices in ({"arm": "ur_rtde"}, {"arm": "mock"}):
        prof = _refusal(lambda: parse_profile({**d, "devices": {**d.get("devices", {}), **devices}}))
        assert prof == arm


@given(st.lists(st.floats(-500, 500), min_size=3, max_size=3), st.lists(st.floats(-500, 500), min_size=3, max_size=3),
       st.floats(-100, 100), st.floats(0, 300))
def test_the_profile_and_the_real_arm_refuse_the_same_safety_limits(lo, hi, table_z, min_height):
    from flexflip_cli.backends.hw_config import SafetyConfig

    safety = {"workspace_min_mm": lo, "workspace_max_mm": hi, "table_z_mm": table_z, "min_tcp_height_mm": min_height}
    d = raw()
    d["safety"] = {**d["safety"], **safety}
    assert _refusal(lambda: parse_profile(d)) == _refusal(lambda: SafetyConfig.from_mapping(safety))


def test_init_profile_writes_a_commented_template_every_loader_accepts(tmp_path):
    from helpers import invoke

    from flexflip_cli.vision.config import load_vision_tables

    out = tmp_path / "rig.toml"
    r = invoke("init-profile", out, "--name", "lab-ur5")
    assert r.exit_code == 0, r.output
    assert r.stdout.strip() == str(out) and "SET" in r.stderr
    text = out.read_text()
    assert text.count("# SET") >= 10 and text.lstrip().startswith("#")
    prof = load_profile(out)
    assert prof.name == "lab-ur5" and not prof.is_mock  # a real rig's devices, to fill in
    assert prof.devices == {"arm": "ur_rtde", "regulators": "serial", "camera": "opencv", "localizer": "apriltag",
                            "judge": "vision"}
    camera, tag = load_vision_tables(out)
    assert (camera.width, tag.family) == (1280, "tag36h11")
    # The loader reads every table of it: a typo in any is named.
    for table in ("arm", "regulators.serial", "camera", "tag"):
        bad = tmp_path / f"bad-{table}.toml"
        bad.write_text(text.replace(f"\n[{table}]", f"\n[{table}]\ntypo_key = 1", 1))
        with pytest.raises(ProfileError, match="typo_key"):
            load_profile(bad)
    # Its limits admit the default grid, and a dry run on it runs.
    assert invoke("plan", "--profile", out).exit_code == 0
    r = invoke("sweep", "--profile", out, "--dry-run", "--x", "60:60:10", "--z", "126:127:1", "--theta", "6:6:1",
               "--repeats", "2", "--out", tmp_path / "run", "--no-progress")
    assert r.exit_code == 0, r.output
    # The other name of the command writes the same file.
    assert invoke("profile-template", tmp_path / "same.toml", "--name", "lab-ur5").exit_code == 0
    assert (tmp_path / "same.toml").read_text() == text


@pytest.mark.parametrize("case", ["exists", "no-dir", "bad-name"])
def test_init_profile_bad_input_exits_2_and_writes_nothing(tmp_path, case):
    from helpers import invoke, tree

    (tmp_path / "rig.toml").write_text("mine\n")
    args = {"exists": [tmp_path / "rig.toml"], "no-dir": [tmp_path / "no" / "rig.toml"],
            "bad-name": [tmp_path / "new.toml", "--name", "my rig"]}[case]
    before = tree(tmp_path)
    r = invoke("init-profile", *args)
    assert r.exit_code == 2 and r.stdout == "" and r.stderr.count("\n") == 1 and r.stderr.startswith("flexflip: error: ")
    assert tree(tmp_path) == before and (tmp_path / "rig.toml").read_text() == "mine\n"
