"""The table scripts of docs/results/ run on the committed files and give back the committed tables."""

import ast
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
RESULTS = ROOT / "docs" / "results"


def run(script: Path, *args: str, cwd: Path = ROOT) -> str:
    env = {**os.environ, "PYTHONPATH": str(ROOT), "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
    proc = subprocess.run([sys.executable, str(script), *args], cwd=cwd, env=env, capture_output=True, text=True,
                          timeout=600)
    assert proc.returncode == 0, proc.stderr[-2000:]
    return proc.stdout


def tables(text: str) -> list[str]:
    """The markdown tables of a script's output (blocks of lines starting with ``|``)."""
    return [block.strip() for block in text.split("\n\n") if block.strip().startswith("|")]


@pytest.mark.parametrize("result", ["ttt_lift", "ttt_lift_1000"])
def test_make_tables_reproduces_tables_json_and_the_readmes_tables(result, tmp_path):
    # run on a copy: the script writes tables.json beside the scene files it reads
    for part in ("test", "training_seeds"):
        if (RESULTS / result / part).is_dir():
            shutil.copytree(RESULTS / result / part, tmp_path / result / part)
    out = run(RESULTS / "ttt_lift" / "make_tables.py", str(tmp_path / result / "test" / "ttt_ablations"))
    assert (tmp_path / result / "test" / "tables.json").read_bytes() == (RESULTS / result / "test" / "tables.json").read_bytes()
    readme = (RESULTS / result / "README.md").read_text()
    printed = tables(out)
    assert len(printed) >= 3 and [t for t in printed if t not in readme] == []


def test_quickstart_steps_summary_is_reproduced(tmp_path):
    folder = RESULTS / "quickstart_steps"
    for path in [folder / "summarize.py", *folder.glob("steps600-s*.json")]:
        shutil.copy(path, tmp_path / path.name)
    out = run(tmp_path / "summarize.py")
    assert (tmp_path / "summary.json").read_bytes() == (folder / "summary.json").read_bytes()
    assert "| test | 44/50, 48/50, 49/50 | 141/150 = 94.0% [89.0%, 96.8%] |" in out


@pytest.mark.parametrize("script", ["ttt_lift/noise_floor.py", "ttt_lift_1000/auto_decisions.py"])
def test_scripts_that_need_uncommitted_inputs_still_import(script):
    # noise_floor.py reads held-out stores and auto_decisions.py a policy folder, neither committed: what can be
    # checked here is that every name they import still exists (noise_floor.py's had moved)
    tree = ast.parse((RESULTS / script).read_text())
    imports = [ast.unparse(node) for node in tree.body if isinstance(node, (ast.Import, ast.ImportFrom))]
    assert imports
    code = f"import sys; sys.path.insert(0, {str(ROOT)!r})\n" + "\n".join(imports)
    proc = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]


def test_the_results_index_names_every_result():
    index = (RESULTS / "README.md").read_text()
    results = [p.name + "/" for p in RESULTS.iterdir() if p.is_dir()] + [
        p.name for p in RESULTS.glob("*.md") if p.name not in ("README.md", "recipe_notes.md")]
    assert results and [name for name in results if f"]({name}" not in index] == []


def test_the_guard_table_is_reproduced_from_its_scene_files(tmp_path):
    # run on a copy: the script writes tables.json beside the runs it reads
    folder = RESULTS / "ttt_guard"
    for part in ("guarded", "unguarded"):
        shutil.copytree(folder / part, tmp_path / part)
    out = run(folder / "make_table.py", str(tmp_path))
    assert (tmp_path / "tables.json").read_bytes() == (folder / "tables.json").read_bytes()
    readme = (folder / "README.md").read_text()
    printed = tables(out)
    assert len(printed) == 2 and [t for t in printed if t not in readme] == []
