"""Hostile YAML is refused quickly, naming file:line: aliases, size, node count, depth, non-finite numbers."""

from __future__ import annotations

import resource
import subprocess
import sys
from pathlib import Path

import pytest

from irmap.framework.errors import ManifestError
from irmap.framework.yamlconf import MAX_BYTES, MAX_DEPTH, MAX_NODES, SourceMap, apply_override, load_yaml, parse_yaml

REPO = Path(__file__).resolve().parents[2]

# "Billion laughs": 9 levels of 9 aliases, 9^9 (387 M) strings once expanded.
BOMB = "session: bomb\n" + "".join(
    f"{chr(97 + k)}: &{chr(97 + k)} [" + ",".join([f"*{chr(96 + k)}"] * 9 if k else ['"lol"'] * 9) + "]\n"
    for k in range(9)
)

#: what the CLI may use while refusing a bomb; expanding it takes far more (over 3 GB)
AS_LIMIT = 1536 << 20


def _limited() -> None:
    resource.setrlimit(resource.RLIMIT_AS, (AS_LIMIT, AS_LIMIT))


def irmap(*args: str, cwd: Path = REPO) -> subprocess.CompletedProcess:
    # The timeout is a safety net against a hang, not a measurement.
    return subprocess.run([sys.executable, "-m", "irmap.framework.cli", *args], capture_output=True, text=True,
                          timeout=60, preexec_fn=_limited, cwd=cwd)


def refused(text: str, tmp_path: Path, name: str = "x.yaml") -> ManifestError:
    path = tmp_path / name
    path.write_text(text)
    with pytest.raises(ManifestError) as err:
        load_yaml(path)
    return err.value


def test_alias_bomb_is_refused_at_its_first_alias_by_the_cli(tmp_path):
    path = tmp_path / "bomb.yaml"
    path.write_text(BOMB)
    assert len(BOMB) < 400
    proc = irmap("check", str(path))
    assert proc.returncode == 2, proc.stderr
    assert proc.stderr == (f"error: {path}: invalid\n  {path}:3: YAML aliases (*a) are not supported, "
                           "nor merge keys (<<) that use them: write the value out in full\n")


def test_merge_key_with_an_alias_is_refused(tmp_path):
    err = refused("base: &base {rate_hz: 10}\nnodes:\n  sim:\n    <<: *base\n", tmp_path)
    assert err.problems == [f"{tmp_path / 'x.yaml'}:4: YAML aliases (*base) are not supported, "
                            "nor merge keys (<<) that use them: write the value out in full"]


def test_an_alias_in_a_set_value_stays_a_string():
    data, smap = {"a": 1}, SourceMap("m.yaml")
    apply_override(data, smap, ("b",), "[&x [1, 2], *x, *x]", "--set b=...")
    assert data["b"] == "[&x [1, 2], *x, *x]"


def test_file_size_is_bounded_before_parsing(tmp_path):
    at_limit = tmp_path / "at.yaml"
    at_limit.write_text("a: 1\n#" + "x" * (MAX_BYTES - 7) + "\n")
    assert at_limit.stat().st_size == MAX_BYTES
    assert load_yaml(at_limit)[0] == {"a": 1}
    over = tmp_path / "over.yaml"
    over.write_text("a: 1\n#" + "x" * (MAX_BYTES - 6) + "\n")
    with pytest.raises(ManifestError) as err:
        load_yaml(over)
    assert str(err.value) == f"{over}: file too large\n  irmap reads YAML files of at most {MAX_BYTES} bytes (is this the right file?)"


@pytest.mark.skipif(not Path("/dev/zero").exists(), reason="needs /dev/zero")
def test_an_endless_file_is_refused():
    with pytest.raises(ManifestError, match="file too large"):
        load_yaml("/dev/zero")


def test_node_count_is_bounded(tmp_path):
    # the mapping, its key and the list are 3 values: MAX_NODES - 3 items fill the budget exactly
    data, _ = parse_yaml("x: [" + ",".join(["0"] * (MAX_NODES - 3)) + "]\n", "fits.yaml")
    assert len(data["x"]) == MAX_NODES - 3
    err = refused("x:\n" + "- 0\n" * (MAX_NODES - 2), tmp_path)
    assert err.problems == [f"{tmp_path / 'x.yaml'}:{MAX_NODES - 1}: more than {MAX_NODES} values in one document: "
                            "irmap documents are far smaller (is this the right file?)"]


def test_nesting_depth_is_bounded_without_recursing_to_the_end(tmp_path):
    assert parse_yaml("[" * MAX_DEPTH + "]" * MAX_DEPTH, "deep.yaml")[0] is not None
    with pytest.raises(ManifestError) as err:
        parse_yaml("[" * (MAX_DEPTH + 1) + "]" * (MAX_DEPTH + 1), "deep.yaml")
    assert err.value.problems == [f"deep.yaml:1: nested more than {MAX_DEPTH} levels deep"]
    err = refused("x: " + "[" * 200_000 + "]" * 200_000 + "\n", tmp_path)  # a RecursionError without the bound
    assert err.problems == [f"{tmp_path / 'x.yaml'}:1: nested more than {MAX_DEPTH} levels deep"]


@pytest.mark.parametrize("value, why", [
    (".inf", "must be a finite number"),
    ("-.Inf", "must be a finite number"),
    (".nan", "must be a finite number"),
    ("1.0e+999", "must be a finite number"),            # a YAML float that overflows
    ("inf", "must be a finite number ('inf' reads as inf)"),  # YAML strings that pydantic reads as floats
    ("-Infinity", "must be a finite number ('-Infinity' reads as -inf)"),
    ("NaN", "must be a finite number ('NaN' reads as nan)"),
    ("1e999", "must be a finite number ('1e999' reads as inf)"),
])
def test_non_finite_numbers_are_refused_at_their_field(tmp_path, value, why):
    err = refused(f"name: w\narena:\n  size: [1.0, 0.8]\nobstacles:\n  - {{center: [0.5, {value}]}}\n", tmp_path)
    assert err.problems == [f"{tmp_path / 'x.yaml'}:5 obstacles.0.center.1: {why}"]


def test_every_non_finite_number_is_named(tmp_path):
    err = refused("a: .inf\nb:\n  c: [1, 2, .nan]\nd: information\n", tmp_path)
    assert err.problems == [f"{tmp_path / 'x.yaml'}:1 a: must be a finite number",
                            f"{tmp_path / 'x.yaml'}:3 b.c.2: must be a finite number"]


@pytest.mark.parametrize("raw", [".inf", "inf", "[1, .nan]"])
def test_non_finite_set_values_are_refused_naming_the_override(raw):
    data, smap = {"nodes": {}}, SourceMap("m.yaml")
    with pytest.raises(ManifestError) as err:
        apply_override(data, smap, ("nodes", "sim", "config", "duration_s"), raw, f"--set sim.duration_s={raw}")
    loc = "nodes.sim.config.duration_s" + (".1" if raw.startswith("[") else "")
    assert err.value.problems[0].startswith(f"--set sim.duration_s={raw} {loc}: must be a finite number")
    assert data == {"nodes": {}}  # nothing was set


@pytest.mark.parametrize("text, problem", [
    ("x: " + "9" * 5000 + "\n", "cannot read this value (Exceeds the limit (4300 digits) for integer string "
                                "conversion: value has 5000 digits)"),
    ("a: 1\nx: 2024-13-45\n", "cannot read this value (month must be in 1..12)"),
])
def test_unreadable_values_name_their_line(tmp_path, text, problem):
    err = refused(text, tmp_path)
    assert err.problems == [f"{tmp_path / 'x.yaml'}:{text.count(chr(10))}: {problem}"]


def test_text_that_is_not_utf8_names_its_line(tmp_path):
    path = tmp_path / "x.yaml"
    path.write_bytes(b"a: 1\nb: caf\xe9\n")
    with pytest.raises(ManifestError) as err:
        load_yaml(path)
    assert err.value.headline == f"{path}:2: not UTF-8 text"


def test_the_shipped_manifests_still_check(tmp_path):
    for name in ("demo", "compare", "swap"):
        proc = irmap("check", f"deploy/{name}.yaml")
        assert proc.returncode == 0 and proc.stdout.startswith(f"deploy/{name}.yaml: ok: session"), proc.stderr
