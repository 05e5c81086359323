"""The documentation matches the code: commands, options, config keys, defaults, outputs, CI.

- every command and option of the CLI is documented in docs/cli.md (and every command in the
  README);
- every config key reachable from `SceneConfig` and `JobConfig` is documented (its key path in
  backquotes, as the docs' tables write it), with its default, and carries a description;
- every configs/*.toml loads as a run config; the TOML examples of docs/cli.md are valid;
- the README's test command is what .ci/run runs.
"""

from __future__ import annotations

import os
import re
import shutil
import subprocess
import sys
import typing
from pathlib import Path

import pytest
from pydantic import BaseModel
from pydantic_core import PydanticUndefined

from distmocap.cli import EXIT_INTERNAL_ERROR, EXIT_INTERRUPTED, EXIT_USER_ERROR, main
from distmocap.jobs import JobConfig, load_job
from distmocap.pipeline import FRAME_LOG_COLUMNS, RunSummary
from distmocap.scene.scenarios import SceneConfig, SceneStats

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
CLI_MD = ROOT / "docs" / "cli.md"
CI_SCRIPT = ROOT / ".ci" / "run"
TEST_COMMAND = "python -m pytest -q"
KEY_DOCS = [ROOT / "docs" / name for name in ("scenarios.md", "cli.md", "reconstruction.md", "runtime.md")]

needs_readme = pytest.mark.skipif(not README.exists(),
                                  reason="README.md does not exist yet (the lead writes it)")


def cli_md() -> str:
    return CLI_MD.read_text(encoding="utf-8")


def key_docs() -> str:
    return "\n".join(p.read_text(encoding="utf-8") for p in KEY_DOCS if p.exists())


def long_options(command) -> list[str]:
    return [opt for param in command.params for opt in param.opts if opt.startswith("--")]


def section(text: str, heading: str) -> str:
    """The text under the markdown heading `heading` up to the next heading of its level."""
    lines = text.splitlines()
    for i, line in enumerate(lines):
        m = re.match(r"^(#+) (.*)$", line)
        if m and m.group(2).strip() == heading:
            level = len(m.group(1))
            body = []
            for nxt in lines[i + 1:]:
                n = re.match(r"^(#+) ", nxt)
                if n and len(n.group(1)) <= level:
                    break
                body.append(nxt)
            return "\n".join(body)
    raise AssertionError(f"docs/cli.md has no heading {heading!r}")


# --------------------------------------------------------------------------------------------
# config models
# --------------------------------------------------------------------------------------------


def _models_in(annotation) -> list[type[BaseModel]]:
    if isinstance(annotation, type) and issubclass(annotation, BaseModel):
        return [annotation]
    found = []
    for arg in typing.get_args(annotation):
        found.extend(_models_in(arg))
    return found


def _is_list(annotation) -> bool:
    if typing.get_origin(annotation) in (list, tuple):
        return True
    return any(_is_list(arg) for arg in typing.get_args(annotation))


def config_fields(model: type[BaseModel], prefix: str = ""):
    """(key path, model, field name, FieldInfo) of every key, recursively through nested
    models, lists, unions and Optional; lists of tables are written ``rigs[].kind``."""
    for name, info in model.model_fields.items():
        path = prefix + name
        yield path, model, name, info
        nested = _models_in(info.annotation)
        sub_prefix = path + ("[]." if _is_list(info.annotation) else ".")
        for sub in nested:
            yield from config_fields(sub, sub_prefix)


ALL_FIELDS = list(config_fields(SceneConfig)) + list(config_fields(JobConfig))


def toml_value(value) -> str:
    """A default as the docs write it (TOML syntax)."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, str):
        return f'"{value}"'
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(toml_value(v) for v in value) + "]"
    return repr(value)


def test_walk_reaches_every_table():
    paths = {p for p, *_ in ALL_FIELDS}
    for path in ("room.size", "rigs[].kind", "rigs[].position_min", "subjects[].motion.kind",
                 "subjects[].motion.speed_m_s", "subjects[].placements[].yaw_deg",
                 "detection.noise_px", "output.centroid_format", "run.mode", "capture.truth",
                 "reconstruction.camera_error_px", "reconstruction.merge_duplicates",
                 "evaluation.tolerance_mm"):
        assert path in paths, path


def test_every_config_key_is_documented():
    text = key_docs()
    missing = sorted({path for path, *_ in ALL_FIELDS if f"`{path}`" not in text})
    assert not missing, f"config keys missing from {[p.name for p in KEY_DOCS]}: {missing}"


def test_every_documented_default_matches_the_code():
    rows = [line for line in key_docs().splitlines() if line.startswith("| `")]
    wrong = []
    for path, model, name, info in ALL_FIELDS:
        mine = [r for r in rows if r.startswith(f"| `{path}` |")]
        if not mine:
            continue  # reported by test_every_config_key_is_documented
        if name == "kind" and len(typing.get_args(info.annotation)) == 1:
            continue  # the tag of a table type: one row lists all kinds
        if info.default is PydanticUndefined and info.default_factory is None:
            expected = "required"
        elif info.default is None or info.default is PydanticUndefined or \
                isinstance(info.default, BaseModel):
            continue  # none / defaults of a table: free wording
        else:
            expected = f"`{toml_value(info.default)}`"
        if not any(expected in r for r in mine):
            wrong.append(f"{path} ({model.__name__}): expected {expected}")
    assert not wrong, wrong


def test_every_config_field_has_a_description():
    bare = sorted({f"{model.__name__}.{name}" for _, model, name, info in ALL_FIELDS
                   if not (info.description or "").strip()})
    assert not bare, f"fields without Field(description=...): {bare}"


@pytest.mark.parametrize("path", sorted((ROOT / "configs").glob("*.toml")), ids=lambda p: p.name)
def test_configs_load_as_run_configs(path):
    scene, job = load_job(path)
    assert isinstance(job, JobConfig)
    assert (scene is None) != (job.capture is None)
    if scene is not None:
        assert isinstance(scene, SceneConfig) and scene.frames >= 1


def test_configs_folder_is_not_empty():
    assert len(list((ROOT / "configs").glob("*.toml"))) >= 5


def test_toml_examples_in_cli_md_are_valid_run_configs(tmp_path):
    blocks = re.findall(r"```toml\n(.*?)```", cli_md(), flags=re.DOTALL)
    assert len(blocks) >= 2
    shutil.copytree(ROOT / "configs", tmp_path / "configs")
    for i, block in enumerate(blocks):
        path = tmp_path / f"example{i}.toml"
        path.write_text(block)
        scene, job = load_job(path)
        assert scene is not None or job.capture is not None


# --------------------------------------------------------------------------------------------
# commands, options, exit codes, outputs
# --------------------------------------------------------------------------------------------


def test_every_command_and_option_is_in_cli_md():
    text = cli_md()
    assert main.commands
    for name, command in main.commands.items():
        body = section(text, f"`distmocap {name}`")
        missing = [opt for opt in long_options(command) if opt not in body and opt != "--help"]
        assert not missing, f"docs/cli.md, distmocap {name}: options not documented: {missing}"


def test_global_options_are_in_cli_md():
    body = section(cli_md(), "Options of every command")
    for opt in long_options(main) + ["--version", "--help"]:
        assert f"`{opt}`" in body, opt


def test_exit_codes_are_in_cli_md():
    body = section(cli_md(), "Errors and exit codes")
    for code in (0, EXIT_USER_ERROR, 2, EXIT_INTERNAL_ERROR, EXIT_INTERRUPTED):
        assert f"| `{code}` |" in body, code


def test_frame_log_columns_are_in_cli_md():
    body = section(cli_md(), "The frame log")
    assert ",".join(FRAME_LOG_COLUMNS) in body
    for column in FRAME_LOG_COLUMNS:
        assert f"| `{column}` |" in body, column
    for status in ("ok", "empty", "lost"):
        assert f"`{status}`" in body, status


def test_json_keys_are_in_cli_md():
    from distmocap.evaluate import evaluate
    text = cli_md()
    for key in RunSummary().to_dict():
        assert f"`{key}`" in section(text, "`distmocap reconstruct`"), key
    ev = evaluate(iter([]), iter([]))
    for key in ev.to_dict():
        assert f"`{key}`" in section(text, "`distmocap evaluate`"), key
    for key in SceneStats.__dataclass_fields__:
        assert f"`{key}`" in section(text, "`distmocap generate`"), key


def test_run_outputs_are_in_cli_md():
    body = section(cli_md(), "Outputs of `run`")
    for name in ("recon.csv", "recon.c3d", "recon.frames.csv", "evaluation.csv", "summary.json",
                 "calibration.toml", "centroids.csv", "truth.csv", "plan.json", "metrics.json",
                 "show.html"):
        assert f"`{name}`" in body, name


def test_run_config_tables_are_in_cli_md():
    text = cli_md()
    for table in ("run", "capture", "reconstruction", "evaluation"):
        assert f"#### `[{table}]`" in text, table
    assert "## Reconstruction parameters" in text


def test_relative_links_in_cli_md_exist():
    for target in re.findall(r"\]\(([^)#]+)(?:#[^)]*)?\)", cli_md()):
        if "://" not in target:
            assert (CLI_MD.parent / target).exists(), target


@needs_readme
def test_every_command_is_in_readme():
    text = README.read_text(encoding="utf-8")
    missing = [name for name in main.commands if f"distmocap {name}" not in text]
    assert not missing, f"README.md does not mention: {missing}"


@needs_readme
def test_readme_test_command_is_what_ci_runs():
    assert TEST_COMMAND in README.read_text(encoding="utf-8")
    assert TEST_COMMAND in CI_SCRIPT.read_text()


# --------------------------------------------------------------------------------------------
# the CI script
# --------------------------------------------------------------------------------------------


def test_ci_script_is_an_executable_strict_bash_script():
    text = CI_SCRIPT.read_text()
    assert text.startswith(("#!/usr/bin/env bash\n", "#!/bin/bash\n"))
    assert "set -euo pipefail" in text
    assert os.access(CI_SCRIPT, os.X_OK), ".ci/run is not executable"
    assert 'python -m pip install -e ".[test]"' in text
    assert TEST_COMMAND in text
    check = subprocess.run(["bash", "-n", str(CI_SCRIPT)], capture_output=True, text=True,
                           check=False)
    assert check.returncode == 0, check.stderr


@pytest.mark.parametrize("pytest_rc, expected", [(0, 0), (1, 1), (2, 2), (5, 1)])
def test_ci_script_runs_install_then_the_tests_and_fails_on_no_tests(pytest_rc, expected,
                                                                      tmp_path):
    """.ci/run with a stand-in `python` that records its calls and fakes pip install and pytest
    (the real suite is not run here)."""
    log = tmp_path / "calls.log"
    fake = tmp_path / "bin" / "python"
    fake.parent.mkdir()
    fake.write_text(f"""#!/usr/bin/env bash
echo "python $*" >> "{log}"
if [ "${{1:-}}" = "-m" ] && [ "${{2:-}}" = "pytest" ]; then
    echo "cwd=$PWD" >> "{log}"; exit {pytest_rc}
fi
if [ "${{1:-}}" = "-m" ] && [ "${{2:-}}" = "pip" ] && [ "${{3:-}}" = "install" ]; then exit 0; fi
exec "{sys.executable}" "$@"
""")
    fake.chmod(0o755)
    env = dict(os.environ, PATH=f"{fake.parent}{os.pathsep}{os.environ['PATH']}", CI="true")
    p = subprocess.run(["bash", str(CI_SCRIPT)], capture_output=True, text=True, env=env,
                       cwd=tmp_path, timeout=60, check=False)
    assert p.returncode == expected, (p.stdout, p.stderr)
    calls = log.read_text().splitlines()
    assert calls[0] == "python --version"
    install = calls.index("python -m pip install -e .[test]")
    tests = calls.index("python -m pytest -q")
    assert install < tests and calls[-1] == f"cwd={ROOT}"
    assert "numpy" in p.stdout and "pytest" in p.stdout  # package versions printed
    if pytest_rc == 5:
        assert "no tests" in p.stderr
