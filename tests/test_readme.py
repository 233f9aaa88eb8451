"""The README stays true: its Python example runs, and its two commands are the ones CI runs."""

import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
README = (ROOT / "README.md").read_text()


def test_first_commands_install_and_run():
    block = re.search(r"```bash\n(.*?)```", README, re.S).group(1)
    commands = [line for line in block.splitlines() if line and not line.startswith("#")]
    assert commands[0] == "pip install -e . && MUJOCO_GL=egl worldagen quickstart"
    assert commands[1] == 'pip install -e ".[test]" && MUJOCO_GL=egl python -m pytest'
    ci = (ROOT / ".ci" / "run").read_text()
    assert 'pip install -q -e ".[test]"' in ci and "\npython -m pytest -q\n" in ci


@pytest.mark.timeout(600)
def test_python_example_runs(capsys):
    code = re.search(r"```python\n(.*?)```", README, re.S).group(1)
    exec(compile(code, "README.md", "exec"), {})
    printed = capsys.readouterr().out.splitlines()
    expected = [re.search(r"# (.*)", line).group(1).split(":")[0] for line in code.splitlines()
                if line.startswith("print(") and "torch.Size" in line]
    shapes = [line for line in printed if line.startswith("torch.Size")]
    assert shapes == expected


@pytest.mark.timeout(900)
def test_the_use_a_trained_policy_snippet_runs_on_robosuite_lift(tmp_path, capsys):
    """The README's "Use a trained policy" code as written, on a small saved policy instead of the quickstart's."""
    import sys

    section = README.split("## Use a trained policy", 1)[1]
    code = re.search(r"```python\n(.*?)```", section, re.S).group(1)
    assert "#" not in code.split("env.rollout")[0], "the snippet runs as written, nothing commented out"
    sys.path.insert(0, str(Path(__file__).parent))
    from test_policy import make_policy

    folder = make_policy().save_pretrained(tmp_path / "step-000600")  # a 32 px policy for robosuite/Lift
    exec(compile(code.replace("runs/lift/checkpoints/step-000600", str(folder)), "README.md", "exec"), {})
    assert capsys.readouterr().out.strip().splitlines()[-1] in ("tensor(False)", "tensor(True)")
