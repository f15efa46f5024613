"""Configuration: the embedded default, every kind of mistake an operator makes, `--set`,
`cellctl check-config`, and the reference doc that must not fall behind the schema."""

from __future__ import annotations

import textwrap
from pathlib import Path

import pytest
import yaml

from cellctl.cli import main
from cellctl.config import ConfigError, Settings, default_config_path, load_settings
from cellctl.config import parse_override as parse
from tests.conftest import load_script

ROOT = Path(__file__).resolve().parent.parent
SIM = ROOT / "config" / "sim.yaml"
DOC = ROOT / "docs" / "configuration.md"


def write(tmp_path: Path, text: str, name: str = "cell.yaml") -> Path:
    path = tmp_path / name
    path.write_text(textwrap.dedent(text).lstrip("\n"), encoding="utf-8")
    return path


def error_text(path: Path | None = None, overrides: tuple[str, ...] = ()) -> ConfigError:
    with pytest.raises(ConfigError) as exc:
        load_settings(path, overrides)
    return exc.value


# --- the embedded default ----------------------------------------------------------------


def test_sim_yaml_is_the_embedded_default() -> None:
    assert default_config_path().resolve() == SIM.resolve()
    assert load_settings(SIM) == Settings()
    assert load_settings() == Settings()  # no --config: the embedded file


def test_sim_yaml_shows_every_key() -> None:
    """config/sim.yaml documents the defaults by listing them: none may be missing."""
    data = yaml.safe_load(SIM.read_text(encoding="utf-8"))

    def flat(d: dict, prefix: str = "") -> set[str]:
        out = set()
        for k, v in d.items():
            out |= flat(v, f"{prefix}{k}.") if isinstance(v, dict) else {f"{prefix}{k}"}
        return out

    expected = flat(Settings().model_dump(mode="json", by_alias=True))
    assert flat(data) == expected


def test_empty_file_takes_all_defaults(tmp_path: Path) -> None:
    assert load_settings(write(tmp_path, "# nothing set\n")) == Settings()


def test_partial_file_keeps_other_defaults(tmp_path: Path) -> None:
    s = load_settings(write(tmp_path, """
        profiler:
          fill:
            over_min: 0.95
    """))
    assert s.profiler.fill.over_min == 0.95
    assert s.profiler.fill.under_max == Settings().profiler.fill.under_max
    assert s.profiler.slice_mm == Settings().profiler.slice_mm


def test_use_default_false_gives_schema_defaults() -> None:
    assert load_settings(None, use_default=False) == Settings()


# --- one problem, precisely explained ----------------------------------------------------

CASES = {
    # name: (yaml, line, dotted key, value as shown, what is allowed)
    "unknown key": (
        """
        cell:
          name: lab
        profiler:
          min_pionts: 30
        """,
        4, "profiler.min_pionts", "30", "did you mean 'min_points'?",
    ),
    "unknown section": (
        """
        loging:
          level: debug
        """,
        1, "loging", "{'level': 'debug'}", "did you mean 'logging'?",
    ),
    "wrong type": (
        """
        profiler:
          min_points: many
        """,
        2, "profiler.min_points", "'many'", "an integer >= 5 and <= 100000",
    ),
    "out of range": (
        """
        profiler:
          slice_mm: 80
        """,
        2, "profiler.slice_mm", "80", "a number > 0.0 and <= 50.0",
    ),
    "below range": (
        """
        profiler:
          max_yaw_deg: -1.5
        """,
        2, "profiler.max_yaw_deg", "-1.5", ">= 0.0 and <= 45.0",
    ),
    "bad enum": (
        """
        profiler:
          method: magic
        """,
        2, "profiler.method", "'magic'", "one of 'fit', 'gradient'",
    ),
    "bad nested enum": (
        """
        profiler:
          gradient:
            kernel: canny
        """,
        3, "profiler.gradient.kernel", "'canny'", "one of 'sobel', 'prewitt'",
    ),
    "string too long": (
        """
        cell:
          name: %s
        """ % ("x" * 65),
        2, "cell.name", "'xxxx", "at most 64 characters",
    ),
    "invalid nested model": (
        """
        profiler:
          fill:
            under_max: 0.95
            over_min: 0.9
        """,
        2, "profiler.fill", "'under_max': 0.95", "under_max (0.95) must be below over_min (0.9)",
    ),
    "non-rigid correction": (
        """
        camera:
          plane_correction:
            - [2.0, 0.0, 0.0, 0.0]
            - [0.0, 1.0, 0.0, 0.0]
            - [0.0, 0.0, 1.0, 0.0]
            - [0.0, 0.0, 0.0, 1.0]
        """,
        2, "camera.plane_correction", "[[2.0, 0.0, 0.0, 0.0]",
        "must be a rotation (orthonormal, det +1)",
    ),
    "correction with a bad last row": (
        """
        camera:
          plane_correction: [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 1, 1]]
        """,
        2, "camera.plane_correction", "[0, 0, 1, 1]", "last row must be [0, 0, 0, 1]",
    ),
    "mirror correction": (
        """
        camera:
          plane_correction: [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, -1, 0], [0, 0, 0, 1]]
        """,
        2, "camera.plane_correction", "[0, 0, -1, 0]", "det +1",
    ),
    "section given a value": (
        """
        camera: identity
        """,
        1, "camera", "'identity'", "a section with keys depth_units_m, driver, fake",
    ),
}


@pytest.mark.parametrize("case", CASES, ids=list(CASES))
def test_one_problem_names_file_line_key_value_and_allowed(tmp_path: Path, case: str) -> None:
    text, line, key, value, allowed = CASES[case]
    path = write(tmp_path, text)
    exc = error_text(path)
    message = str(exc)
    assert f"{path}:{line}: {key} = " in message
    assert value in message
    assert allowed in message
    assert len(exc.problems) == 1, message
    problem = exc.problems[0]
    assert (problem.source, problem.key) == (f"{path}:{line}", key)


def test_unknown_key_lists_what_is_allowed(tmp_path: Path) -> None:
    message = str(error_text(write(tmp_path, "logging:\n  levle: debug\n")))
    assert "did you mean 'level'?" in message
    assert "allowed here: format, level" in message


def test_unknown_key_without_close_match_still_lists_allowed(tmp_path: Path) -> None:
    message = str(error_text(write(tmp_path, "cell:\n  exposure: 3\n")))
    assert "cell.exposure = 3: unknown key (allowed here: name)" in message
    assert "did you mean" not in message


def test_wrong_matrix_shape_is_reported(tmp_path: Path) -> None:
    path = write(tmp_path, "camera:\n  plane_correction: [[1, 0], [0, 1]]\n")
    exc = error_text(path)
    assert all(p.source == f"{path}:2" for p in exc.problems)
    assert all(p.key.startswith("camera.plane_correction") for p in exc.problems)
    assert "a 4x4 matrix: 4 lists of 4 numbers" in str(exc)


# --- file-level problems -----------------------------------------------------------------


def test_invalid_yaml_names_file_and_line(tmp_path: Path) -> None:
    path = write(tmp_path, "cell:\n  name: lab\nprofiler:\n  method: [fit\n")
    message = str(error_text(path))
    assert message.startswith(f"{path}:")
    assert "not valid YAML" in message
    line = int(message.split(":")[1])
    assert 4 <= line <= 5  # the unclosed list; PyYAML reports where it gave up


def test_tab_indentation_is_invalid_yaml(tmp_path: Path) -> None:
    path = write(tmp_path, "profiler:\n\tmethod: fit\n")
    message = str(error_text(path))
    assert message.startswith(f"{path}:2: not valid YAML")


def test_top_level_list_says_a_mapping_is_needed(tmp_path: Path) -> None:
    path = write(tmp_path, "- cell\n- profiler\n")
    message = str(error_text(path))
    assert str(path) in message
    assert "top level must be a mapping of sections, got list" in message


def test_top_level_scalar_says_a_mapping_is_needed(tmp_path: Path) -> None:
    message = str(error_text(write(tmp_path, "just text\n")))
    assert "must be a mapping of sections, got str" in message


def test_missing_file_names_it(tmp_path: Path) -> None:
    path = tmp_path / "nope.yaml"
    message = str(error_text(path))
    assert f"cannot read configuration {path}" in message
    assert "No such file or directory" in message


def test_directory_instead_of_file_names_it(tmp_path: Path) -> None:
    message = str(error_text(tmp_path))
    assert f"cannot read configuration {tmp_path}" in message


# --- all problems at once ----------------------------------------------------------------


def test_every_problem_is_reported_at_once(tmp_path: Path) -> None:
    path = write(tmp_path, """
        cell:
          name: ""
        logging:
          level: loud
        profiler:
          method: magic
          slice_mm: -1
          min_points: many
          shap: box
          fill:
            under_max: 0.95
            over_min: 0.9
    """)
    exc = error_text(path)
    found = {(p.source, p.key) for p in exc.problems}
    assert found == {
        (f"{path}:2", "cell.name"),
        (f"{path}:4", "logging.level"),
        (f"{path}:6", "profiler.method"),
        (f"{path}:7", "profiler.slice_mm"),
        (f"{path}:8", "profiler.min_points"),
        (f"{path}:9", "profiler.shap"),
        (f"{path}:10", "profiler.fill"),
    }
    message = str(exc)
    assert message.startswith("invalid configuration:\n")
    assert message.count("\n") == len(found)
    assert "did you mean 'shape'?" in message


# --- --set -------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("text", "key", "value"),
    [
        ("profiler.min_points=30", "profiler.min_points", 30),
        ("profiler.slice_mm=1.25", "profiler.slice_mm", 1.25),
        ("profiler.gradient.gaussian=false", "profiler.gradient.gaussian", False),
        ("profiler.method=gradient", "profiler.method", "gradient"),
        ("cell.name='123'", "cell.name", "123"),
        ("cell.name = a=b", "cell.name", "a=b"),  # only the first '=' splits
        ("camera.plane_correction=[[1, 0], [0, 1]]", "camera.plane_correction", [[1, 0], [0, 1]]),
        ("cell.name=", "cell.name", ""),
    ],
)
def test_parse_override_reads_values_as_yaml(text: str, key: str, value: object) -> None:
    assert parse(text) == (key, value)


def test_overrides_apply_on_top_of_the_file(tmp_path: Path) -> None:
    path = write(tmp_path, "profiler:\n  min_points: 40\n  method: gradient\n")
    s = load_settings(path, [
        "profiler.min_points=30",
        "profiler.slice_mm=1.25",
        "profiler.gradient.gaussian=false",
        "camera.plane_correction=[[1,0,0,0.01],[0,1,0,0],[0,0,1,-0.002],[0,0,0,1]]",
        "cell.name=bay-3",
    ])
    assert s.profiler.min_points == 30
    assert s.profiler.method == "gradient"  # from the file, untouched
    assert s.profiler.slice_mm == 1.25
    assert s.profiler.gradient.gaussian is False
    assert s.camera.plane_correction[0][3] == 0.01
    assert s.camera.plane_correction[2][3] == -0.002
    assert s.cell.name == "bay-3"


def test_later_override_wins() -> None:
    s = load_settings(None, ["profiler.min_points=30", "profiler.min_points=50"])
    assert s.profiler.min_points == 50


def test_override_can_fix_a_file(tmp_path: Path) -> None:
    path = write(tmp_path, "profiler:\n  method: magic\n")
    assert load_settings(path, ["profiler.method=fit"]).profiler.method == "fit"


def test_override_error_names_the_override() -> None:
    exc = error_text(None, ("profiler.min_points=many",))
    assert [p.source for p in exc.problems] == ["--set profiler.min_points"]
    message = str(exc)
    assert "--set profiler.min_points: profiler.min_points = 'many'" in message
    assert "an integer >= 5 and <= 100000" in message


def test_override_unknown_key_suggests() -> None:
    message = str(error_text(None, ("profiler.methd=fit",)))
    assert "--set profiler.methd: profiler.methd = 'fit': unknown key" in message
    assert "did you mean 'method'?" in message


def test_override_and_file_problems_reported_together(tmp_path: Path) -> None:
    path = write(tmp_path, "logging:\n  level: loud\n")
    exc = error_text(path, ("profiler.slice_mm=0",))
    assert {p.source for p in exc.problems} == {f"{path}:2", "--set profiler.slice_mm"}


@pytest.mark.parametrize(
    ("text", "expected"),
    [
        ("profiler.min_points", "--set profiler.min_points: profiler.min_points = (missing): "
                                "expected --set dotted.key=value"),
        ("=3", "expected --set dotted.key=value"),
        ("profiler..min_points=3", "expected --set dotted.key=value"),
        ("cell.name=[unclosed", "--set cell.name=[unclosed: cell.name = '[unclosed': value is "
                                "not valid YAML"),
        ("cell.name.first=x", "--set cell.name.first=x: cell.name.first = 'x': 'cell.name' is "
                              "a value, not a section"),
    ],
)
def test_malformed_override_names_it(text: str, expected: str) -> None:
    assert expected in str(error_text(None, (text,)))


def test_override_breaking_a_cross_field_rule_is_blamed_on_the_override() -> None:
    exc = error_text(SIM, ("profiler.fill.under_max=0.95",))
    assert [p.source for p in exc.problems] == ["--set profiler.fill.under_max"]


def test_a_retract_outside_the_actuators_range_is_refused() -> None:
    exc = error_text(SIM, ("control.retract_s=0.2", "control.retract_level=-1"))
    assert "retract_level (-1) must lie within actuator.min..max (0..6)" in str(exc)
    load_settings(SIM, ["control.retract_s=0.2", "control.retract_level=0"])  # within: fine


# --- cellctl check-config ----------------------------------------------------------------


def test_check_config_prints_effective_settings(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["check-config", str(SIM)]) == 0
    out = capsys.readouterr().out
    assert out.startswith(f"# {SIM}: valid\n")
    assert Settings.model_validate(yaml.safe_load(out)) == Settings()


def test_check_config_fills_defaults_and_applies_overrides(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    path = write(tmp_path, "cell:\n  name: bay-3\n")
    assert main(["check-config", str(path), "--set", "profiler.method=gradient"]) == 0
    effective = yaml.safe_load(capsys.readouterr().out)
    assert effective["cell"]["name"] == "bay-3"
    assert effective["profiler"]["method"] == "gradient"
    assert effective["profiler"]["slice_mm"] == Settings().profiler.slice_mm  # default filled in


def test_check_config_bad_file_exits_2_with_every_problem(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    path = write(tmp_path, "profiler:\n  min_pionts: 30\n  method: magic\n")
    assert main(["check-config", str(path)]) == 2
    captured = capsys.readouterr()
    text = captured.out + captured.err
    assert "valid\n" not in text
    assert f"{path}:2: profiler.min_pionts = 30: unknown key; did you mean 'min_points'?" in text
    assert f"{path}:3: profiler.method = 'magic'" in text


@pytest.mark.parametrize("content", [None, "- a\n", "a: [b\n"], ids=["missing", "list", "yaml"])
def test_check_config_unreadable_file_exits_2(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], content: str | None
) -> None:
    path = tmp_path / "cell.yaml"
    if content is not None:
        path.write_text(content, encoding="utf-8")
    assert main(["check-config", str(path)]) == 2
    captured = capsys.readouterr()
    assert str(path) in captured.out + captured.err


def test_check_config_bad_override_exits_2(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["check-config", str(SIM), "--set", "profiler.slice_mm=0"]) == 2
    captured = capsys.readouterr()
    assert "--set profiler.slice_mm: profiler.slice_mm = 0" in captured.out + captured.err


def test_check_config_validates_overrides_against_the_file(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    path = write(tmp_path, "profiler:\n  fill:\n    over_min: 0.99\n")
    assert main(["check-config", str(path), "--set", "profiler.fill.under_max=0.95"]) == 0


def test_every_command_rejects_a_bad_config(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    path = write(tmp_path, "profiler:\n  method: magic\n")
    assert main(["calibrate", "plane", "unused.npz", "--config", str(path)]) == 2
    err = capsys.readouterr().err
    assert err.startswith("cellctl: invalid configuration:")
    assert f"{path}:2: profiler.method = 'magic'" in err


# --- docs/configuration.md ---------------------------------------------------------------


def _schema_keys(model: type = Settings, prefix: str = "") -> list[str]:
    """Every dotted key, sections included; independent of the generator on purpose."""
    keys = []
    for name, field in model.model_fields.items():
        name = field.alias or name  # the key as written (actuator.register)
        keys.append(prefix + name)
        annotation = field.annotation
        if isinstance(annotation, type) and hasattr(annotation, "model_fields"):
            keys.extend(_schema_keys(annotation, f"{prefix}{name}."))
    return keys


def test_doc_mentions_every_key() -> None:
    doc = DOC.read_text(encoding="utf-8")
    keys = _schema_keys()
    assert len(keys) > 15
    missing = [k for k in keys if f"`{k}`" not in doc]
    assert not missing, f"docs/configuration.md lacks {missing}: run scripts/gen_config_doc.py"


def test_doc_is_what_the_schema_renders() -> None:
    generator = load_script("gen_config_doc")
    assert generator.dotted_keys() == _schema_keys()
    assert DOC.read_text(encoding="utf-8") == generator.render(), (
        "docs/configuration.md is stale: run .venv/bin/python scripts/gen_config_doc.py"
    )


def test_doc_shows_every_default() -> None:
    lines = DOC.read_text(encoding="utf-8").splitlines()
    rows = {line.split("|")[1].strip(): line for line in lines if line.startswith("| `")}
    defaults = Settings().model_dump(mode="json", by_alias=True)
    for key in _schema_keys():
        value = defaults
        for part in key.split("."):
            value = value[part]
        if isinstance(value, dict):
            continue
        shown = "identity" if key == "camera.plane_correction" else f"`{json_like(value)}`"
        assert shown in rows[f"`{key}`"].split("|")[3], key


def json_like(value: object) -> str:
    return str(value).lower() if isinstance(value, bool) else str(value)


def test_capture_window_must_hold_a_frame_period_at_top_speed() -> None:
    """100 mm/s at 30 fps is 3.33 mm a frame: a 2 mm window would miss marks. The error says
    the numbers, which key, and what to change."""
    with pytest.raises(ConfigError) as exc:
        load_settings(None, ["camera.fps=30", "capture.behind_min_mm=8",
                             "capture.behind_max_mm=10"])
    message = str(exc.value)
    assert "capture.behind_max_mm" in message
    assert "8..10 mm (2 mm)" in message and "100 mm/s / 30 fps = 3.33 mm" in message
    assert "behind_max_mm - behind_min_mm >= 3.33" in message
    assert load_settings(None, ["camera.fps=30", "capture.behind_max_mm=11.5"]).capture


def test_capture_window_ends_after_it_starts() -> None:
    with pytest.raises(ConfigError, match=r"behind_max_mm \(5\) must be above behind_min_mm \(8\)"):
        load_settings(None, ["capture.behind_max_mm=5"])
