"""Problem files: every shipped file loads; each kind of bad input gives one clean error."""

from __future__ import annotations

import copy
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import yaml
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from lgpforce.problem import ProblemError, load_problem, parse_problem, world_pose

ROOT = Path(__file__).resolve().parents[1]
PROBLEMS = sorted((ROOT / "problems").glob("*.yaml"))
BASE = ROOT / "problems" / "bottle_fixturing_two_arms.yaml"


def base_data() -> dict:
    return yaml.safe_load(BASE.read_text().replace("\n    on: ", "\n    'on': "))


def write(tmp_path: Path, data: object, name: str = "p.yaml") -> Path:
    path = tmp_path / name
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    return path


def error_of(tmp_path: Path, data: object) -> ProblemError:
    path = write(tmp_path, data)
    with pytest.raises(ProblemError) as info:
        load_problem(path)
    assert str(info.value).startswith(str(path))
    return info.value


@pytest.mark.parametrize("path", PROBLEMS, ids=[p.stem for p in PROBLEMS])
def test_every_shipped_problem_loads(path: Path) -> None:
    problem = load_problem(path)
    assert problem.domain in path.stem or path.stem.startswith("cutting")
    # every object is placed somewhere in the world, above the floor
    for obj in problem.objects:
        assert world_pose(problem, obj.name)[2, 3] >= -1e-9


def test_problem_set_covers_the_paper_settings() -> None:
    names = {load_problem(p).name for p in PROBLEMS}
    for needed in ("bottle-fixturing-two-arms", "bottle-fixturing-one-arm",
                   "bottle-pushtwist-mat", "bottle-robust-surfaces", "nut-second-arm",
                   "nut-weight-spanner", "nut-three-weights", "nut-fingers",
                   "cutting-vise-block", "cutting-knife-top-soft", "cutting-knife-top-hard"):
        assert needed in names
    masses = sorted(o.mass for o in load_problem(ROOT / "problems/nut_three_weights.yaml").objects
                    if o.kind == "weight")
    assert masses == [2.6, 3.5, 4.4]
    soft = load_problem(ROOT / "problems/cutting_knife_top_soft.yaml").task.operations["press"]
    hard = load_problem(ROOT / "problems/cutting_knife_top_hard.yaml").task.operations["press"]
    assert (soft.wrench[2], hard.wrench[2]) == (-3, -5)


def test_yaml_on_key_is_not_a_boolean() -> None:
    # YAML 1.1 reads `on:` as True; our loader must keep it a field name.
    problem = load_problem(BASE)
    assert problem.object("bottle").on == "table"


def test_missing_field(tmp_path: Path) -> None:
    data = base_data()
    del data["objects"][0]["mass"]
    err = error_of(tmp_path, data)
    assert "objects[0].mass: required field is missing" in str(err)


def test_wrong_type(tmp_path: Path) -> None:
    data = base_data()
    data["robots"][0]["grasp"]["normal_force"] = "strong"
    err = error_of(tmp_path, data)
    assert "robots[0].grasp.normal_force: expected a number, got 'strong'" in str(err)


def test_boolean_is_not_a_number(tmp_path: Path) -> None:
    data = base_data()
    data["objects"][0]["mass"] = True
    assert "objects[0].mass: expected a number" in str(error_of(tmp_path, data))


def test_negative_mass(tmp_path: Path) -> None:
    data = base_data()
    data["objects"][1]["mass"] = -0.5
    assert "objects[1].mass: expected a number >= 0" in str(error_of(tmp_path, data))


@pytest.mark.parametrize("mu", [-0.1, 3.5])
def test_friction_out_of_range(tmp_path: Path, mu: float) -> None:
    data = base_data()
    data["surfaces"][1]["mu"] = mu
    message = str(error_of(tmp_path, data))
    assert "surfaces[1].mu: expected a number" in message
    assert (">= 0" in message) if mu < 0 else ("<= 3" in message)


def test_unknown_goal_object(tmp_path: Path) -> None:
    data = base_data()
    data["task"]["goal"] = ["Uncapped lid bottle"]
    assert "task.goal[0]: unknown object 'lid'" in str(error_of(tmp_path, data))


def test_goal_object_of_wrong_kind(tmp_path: Path) -> None:
    data = base_data()
    data["task"]["goal"] = ["Uncapped bottle cap"]
    assert "'bottle' is a bottle, expected a cap" in str(error_of(tmp_path, data))


def test_unknown_goal_predicate(tmp_path: Path) -> None:
    data = base_data()
    data["task"]["goal"] = ["Sliced cap"]
    assert "task.goal[0]: unknown goal 'Sliced cap' for domain bottle" in str(
        error_of(tmp_path, data))


def test_unknown_operation_object(tmp_path: Path) -> None:
    data = base_data()
    data["task"]["operations"]["push_twist"]["object"] = "lid"
    assert "task.operations.push_twist.object: unknown object 'lid'" in str(
        error_of(tmp_path, data))


def test_unknown_robot_model(tmp_path: Path) -> None:
    data = base_data()
    data["robots"][1]["model"] = "ur99"
    assert "robots[1].model: unknown robot model 'ur99'" in str(error_of(tmp_path, data))


def test_missing_urdf_file(tmp_path: Path) -> None:
    data = base_data()
    data["robots"][0]["model"] = "robots/mine.urdf"
    assert "robots[0].model: URDF file 'robots/mine.urdf' not found" in str(
        error_of(tmp_path, data))


def test_unknown_field_is_an_error(tmp_path: Path) -> None:
    data = base_data()
    data["objects"][0]["colour"] = "red"
    assert "objects[0].colour: unknown field" in str(error_of(tmp_path, data))


def test_unknown_support(tmp_path: Path) -> None:
    data = base_data()
    data["objects"][0]["on"] = "shelf"
    assert "objects[0].on: unknown support 'shelf'" in str(error_of(tmp_path, data))


def test_object_floating_above_its_support(tmp_path: Path) -> None:
    data = base_data()
    data["objects"][0]["pose"]["xyz"][2] = 0.05
    assert "objects[0].pose.xyz: z = 0.0500 m but the top of 'table' is at 0.0000 m" in str(
        error_of(tmp_path, data))


def test_object_outside_its_surface(tmp_path: Path) -> None:
    data = base_data()
    data["objects"][0]["pose"]["xyz"][0] = 2.0
    assert "outside the footprint of 'table'" in str(error_of(tmp_path, data))


def test_duplicate_names(tmp_path: Path) -> None:
    data = base_data()
    data["objects"][1]["name"] = "bottle"
    assert "objects[1].name: name 'bottle' is already used by objects[0]" in str(
        error_of(tmp_path, data))


def test_a_key_given_twice_is_an_error(tmp_path: Path) -> None:
    """YAML keeps the last of two equal keys; a problem file names both lines instead (a
    mass of 1.5 kg overridden by a later -4 is not reported as a negative mass)."""
    text = BASE.read_text()
    mass = next(line for line in text.splitlines() if line.strip().startswith("mass:"))
    path = tmp_path / "p.yaml"
    path.write_text(text.replace(mass, mass + "\n" + mass.replace(mass.strip(), "mass: -4"), 1))
    with pytest.raises(ProblemError) as info:
        load_problem(path)
    first = text.splitlines().index(mass) + 1
    assert str(info.value) == (f"{path}: key 'mass' given twice (lines {first} and "
                               f"{first + 1}): remove one")
    # a merge key's values may be overridden: the shipped files use `<<: *anchor`
    assert "<<:" in text and load_problem(BASE).name


def test_unknown_forbidden_action(tmp_path: Path) -> None:
    data = base_data()
    data["task"]["forbid"] = ["pick", "fly"]
    message = str(error_of(tmp_path, data))
    assert "task.forbid[1]: unknown action 'fly' for domain bottle: expected one of" in message
    assert "grasp_twist" in message and "forbid[0]" not in message


def test_attachment_cycle(tmp_path: Path) -> None:
    data = base_data()
    bottle = data["objects"][0]
    del bottle["pose"], bottle["on"]
    bottle["attached"] = {"to": "cap", "pose": {"xyz": [0, 0, -0.1]}}
    assert "attachment cycle" in str(error_of(tmp_path, data))


def test_wrong_shape_type(tmp_path: Path) -> None:
    data = base_data()
    data["objects"][0]["shape"] = {"type": "sphere", "radius": 0.03}
    assert "objects[0].shape: expected type cylinder or box, got 'sphere'" in str(
        error_of(tmp_path, data))


def test_unreadable_file(tmp_path: Path) -> None:
    with pytest.raises(ProblemError, match="file not found"):
        load_problem(tmp_path / "missing.yaml")
    with pytest.raises(ProblemError, match="expected a file, got a directory"):
        load_problem(tmp_path)
    binary = tmp_path / "binary.yaml"
    binary.write_bytes(b"\xff\xfe\x00garbage")
    with pytest.raises(ProblemError, match="cannot read the file"):
        load_problem(binary)


def test_yaml_syntax_error(tmp_path: Path) -> None:
    path = tmp_path / "broken.yaml"
    path.write_text("format: 1\nname: [unclosed\nrobots: {\n")
    with pytest.raises(ProblemError, match=r"YAML syntax error at line \d+, column \d+"):
        load_problem(path)


def test_top_level_not_a_mapping(tmp_path: Path) -> None:
    path = tmp_path / "list.yaml"
    path.write_text("- 1\n- 2\n")
    with pytest.raises(ProblemError, match="expected a mapping of top-level fields"):
        load_problem(path)


def _cli(*args: str) -> subprocess.CompletedProcess:
    exe = shutil.which("lgpforce")
    cmd = [exe] if exe else [sys.executable, "-m", "lgpforce.cli"]
    return subprocess.run([*cmd, *args], capture_output=True, text=True, timeout=120)


def test_cli_check_accepts_all_problems() -> None:
    result = _cli("check", "--quiet", *map(str, PROBLEMS))
    assert result.returncode == 0, result.stderr
    assert result.stdout.count(": ok") == len(PROBLEMS)


def test_cli_check_summary_names_the_scene() -> None:
    result = _cli("check", str(BASE))
    assert result.returncode == 0
    for word in ("bottle-fixturing-two-arms", "left", "right", "table", "red_mat", "vise",
                 "cap", "push_twist"):
        assert word in result.stdout


def test_cli_bad_input_exits_2_without_traceback(tmp_path: Path) -> None:
    data = base_data()
    data["objects"][0]["mass"] = -1
    path = write(tmp_path, data)
    result = _cli("check", str(path))
    assert result.returncode == 2
    assert "Traceback" not in result.stderr
    assert result.stderr.strip().splitlines() == [
        f"error: {path}: objects[0].mass: expected a number >= 0, got -1"]


# --- fuzz: mangled files give a clean ProblemError or a valid problem, nothing else ----------

_scalars = st.one_of(st.none(), st.booleans(), st.integers(-10**6, 10**6),
                     st.floats(allow_nan=True, allow_infinity=True), st.text(max_size=8))
_values = st.recursive(_scalars, lambda inner: st.one_of(
    st.lists(inner, max_size=4), st.dictionaries(st.text(max_size=6), inner, max_size=3)),
    max_leaves=6)


def _paths(node: object, prefix: tuple = ()) -> list[tuple]:
    out = [prefix] if prefix else []
    if isinstance(node, dict):
        for key, value in node.items():
            out += _paths(value, (*prefix, key))
    elif isinstance(node, list):
        for i, value in enumerate(node):
            out += _paths(value, (*prefix, i))
    return out


ALL_PATHS = _paths(base_data())


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(edits=st.lists(st.tuples(st.sampled_from(ALL_PATHS), st.booleans(), _values),
                      min_size=1, max_size=3))
def test_fuzz_mangled_values(edits: list) -> None:
    data = copy.deepcopy(base_data())
    for path, delete, value in edits:
        node = data
        try:
            for key in path[:-1]:
                node = node[key]
            if delete and isinstance(node, dict):
                node.pop(path[-1], None)
            else:
                node[path[-1]] = value
        except (KeyError, IndexError, TypeError):
            continue
    try:
        parse_problem(data, "fuzz.yaml")
    except ProblemError as exc:
        assert str(exc).startswith("fuzz.yaml")
        assert exc.issues


@settings(max_examples=100, deadline=None)
@given(cuts=st.lists(st.tuples(st.integers(0, 4000), st.integers(0, 40), st.text(max_size=3)),
                     min_size=1, max_size=4))
def test_fuzz_mangled_text(tmp_path_factory: pytest.TempPathFactory, cuts: list) -> None:
    text = BASE.read_text()
    for start, length, insert in cuts:
        start %= max(len(text), 1)
        text = text[:start] + insert + text[start + length:]
    path = tmp_path_factory.mktemp("fuzz") / "mangled.yaml"
    path.write_text(text)
    try:
        load_problem(path)
    except ProblemError as exc:
        assert str(exc).startswith(str(path))
