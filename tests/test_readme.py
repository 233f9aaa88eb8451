"""The README stays true: every Python block runs as written, every ``worldagen`` line resolves, its first two
commands and its LIBERO test command are the ones CI runs, and what it names exists."""

import re
import shlex
import sys
from pathlib import Path

import pytest

from worldagen_rl import cli
from worldagen_rl.envs.shifts import SHIFTS

ROOT = Path(__file__).resolve().parents[1]
README = (ROOT / "README.md").read_text()
CI = (ROOT / ".ci" / "run").read_text()

#: the paths the README's examples read that only a finished quickstart writes (run from the checkout's root)
QUICKSTART_POLICY = "runs/lift/checkpoints/step-000600"
#: the README's placeholders for this machine's files: a folder that exists stands in for each
PLACEHOLDERS = ("CLIP_DIR",)


def blocks(language: str) -> list[tuple[str, str]]:
    """``(section, code)`` of every fenced block of ``language``, in order; the section is the heading above it."""
    found, section = [], "top"
    for match in re.finditer(rf"^## ([^\n]*)$|^```{language}\n(.*?)^```", README, re.S | re.M):
        if match.group(1) is not None:
            section = match.group(1).strip()
        else:
            found.append((section, match.group(2)))
    return found


def shell_commands() -> list[list[str]]:
    """Each command of the README's bash blocks as argv: continuations joined, comments dropped, split on ``&&``,
    the leading ``VAR=value`` assignments left out."""
    commands = []
    for _, code in blocks("bash"):
        for line in code.replace("\\\n", " ").splitlines():
            words = shlex.split(line, comments=True)
            while words:
                cut = words.index("&&") if "&&" in words else len(words)
                command, words = words[:cut], words[cut + 1:]
                while command and re.fullmatch(r"[A-Z_][A-Z0-9_]*=.*", command[0]):
                    command = command[1:]
                if command:
                    commands.append(command)
    return commands


def worldagen_argv(command: list[str]) -> list[str] | None:
    """The arguments after ``worldagen`` (or ``-m worldagen_rl``: python, torchrun) of a command, else ``None``."""
    if command[0] == "worldagen":
        return command[1:]
    for i in range(len(command) - 1):
        if command[i:i + 2] == ["-m", "worldagen_rl"]:
            return command[i + 2:]
    return None


WORLDAGEN = [argv for argv in map(worldagen_argv, shell_commands()) if argv is not None]


def test_first_commands_install_and_run():
    block = blocks("bash")[0][1]
    commands = [line for line in block.splitlines() if line and not line.startswith("#")]
    assert commands[0] == "pip install -e . && MUJOCO_GL=egl worldagen quickstart"
    assert commands[1] == 'pip install -e ".[test]" && MUJOCO_GL=egl python -m pytest'
    assert 'pip install -q -e ".[test]"' in CI and "\npython -m pytest -q\n" in CI


def test_the_libero_commands_are_the_ones_ci_runs():
    section = dict(blocks("bash"))["LIBERO"]
    setup, tests = section.strip().splitlines()
    venv, quickstart = setup.split(" && ")
    # CI runs it in the background (its log kept) while the main suites run, and waits for it before the LIBERO line
    assert venv == "scripts/libero_venv.sh" and re.search(rf"^{venv} .*&$", CI, re.M)
    assert quickstart == ("MUJOCO_GL=egl .venv-libero/bin/python -m worldagen_rl quickstart "
                          "recipes/libero_object/quickstart.yaml")  # resolved with the other lines below
    assert tests.startswith("MUJOCO_GL=egl ") and "export MUJOCO_GL=egl" in CI  # .ci/run exports it
    assert f"\n{tests.removeprefix('MUJOCO_GL=egl ')}\n" in CI


def test_the_blocks_are_found():
    """The parsing above sees what a reader sees (a regex that matched nothing would pass every test below)."""
    assert [section for section, _ in blocks("python")] == ["Compose an env with its transforms", "Use a trained policy"]
    verbs = {argv[0] for argv in WORLDAGEN}
    assert {"quickstart", "eval", "ttt", "convert", "pretrain", "compare"} <= verbs
    assert ["pretrain", "recipes/lift/pretrain.yaml", "train.distributed=fsdp"] in WORLDAGEN  # from torchrun's line


@pytest.mark.parametrize("argv", WORLDAGEN, ids=[" ".join(a)[:60] for a in WORLDAGEN])
def test_each_worldagen_line_resolves(argv, capsys, tmp_path):
    """Its verb exists; a recipe verb loads its recipe and keys (``--print-config``), any other verb answers
    ``--help`` and its parser takes the line's arguments."""
    for name in PLACEHOLDERS:
        argv = [arg.replace(name, str(tmp_path)) for arg in argv]
    verb = argv[0]
    assert verb in cli.VERBS, f"README: `worldagen {verb}` is no verb"
    spec = cli.VERBS[verb]
    if spec.takes_recipe:
        code = cli.main([*argv, "--print-config"])
        assert code == 0, f"README: worldagen {' '.join(argv)}: {capsys.readouterr().out.strip()}"
        return
    assert cli.main([verb, "--help"]) == 0
    if spec.parser is not None:  # nothing runs: the arguments are only parsed (no file need exist)
        spec.parser().parse_args(argv[1:])
    for arg in argv[1:]:  # what a verb without a parser of ours reads (a study's file) must be there
        if arg.endswith((".yaml", ".yml")):
            assert (ROOT / arg).is_file(), f"README: worldagen {' '.join(argv)}: no {arg}"


def test_the_shift_names_are_the_registry_s():
    section = README.split("**Evaluate under a shift**", 1)[1].split("**Adapt with TTT**", 1)[0]
    listed = [name for name in re.findall(r"`([a-z_]+)`", section) if name in SHIFTS]
    assert sorted(listed) == sorted(SHIFTS), set(SHIFTS) ^ set(listed)


def slug(heading: str) -> str:
    """GitHub's anchor of a heading: lower case, punctuation but ``-`` and ``_`` dropped, spaces to ``-``."""
    return re.sub(r"[^\w\- ]", "", heading.strip().lower()).replace(" ", "-")


def test_what_it_links_and_names_exists():
    for target, anchor in re.findall(r"\]\(([^)#\s]*)(?:#([^)]*))?\)", README):
        assert not target or (ROOT / target).exists(), f"README links {target}, which does not exist"
        if anchor:
            text = (ROOT / target).read_text() if target else README
            headings = [slug(h) for h in re.findall(r"^#+ (.*)$", text, re.M)]
            assert anchor in headings, f"README links {target}#{anchor}: no such heading"
    for path in re.findall(r"(?:recipes|scripts|docs|tests)/[\w/.-]+\.(?:yaml|sh|md|py)", README):
        assert (ROOT / path).is_file(), f"README names {path}, which does not exist"


def expected_prints(code: str) -> list[tuple[str, ...]]:
    """What the block's ``print`` lines say they print: a trailing comment that starts with ``torch.Size`` or
    ``tensor(``, up to a colon; ``A or B`` for either."""
    expected = []
    for line in code.splitlines():
        comment = re.search(r"^print\(.*\)\s+# ((?:torch\.Size|tensor\().*)", line)
        if comment:
            expected.append(tuple(comment.group(1).split(":")[0].strip().split(" or ")))
    return expected


@pytest.fixture(scope="module")
def trained_policy(tmp_path_factory):
    """The quickstart's policy where it was run here, else a small saved policy for robosuite/Lift in its place."""
    if (ROOT / QUICKSTART_POLICY).is_dir():
        return str(ROOT / QUICKSTART_POLICY)
    sys.path.insert(0, str(Path(__file__).parent))
    from test_policy import make_policy

    return str(make_policy().save_pretrained(tmp_path_factory.mktemp("quickstart") / "step-000600"))


@pytest.mark.timeout(900)
@pytest.mark.parametrize("section,code", blocks("python"), ids=[s for s, _ in blocks("python")])
def test_each_python_block_runs_as_written(section, code, capsys, request):
    """Each block runs as written (a block reading the quickstart's policy reads a small one where the quickstart
    has not run here), and prints what its comments say."""
    assert not any(line.lstrip().startswith("#") for line in code.splitlines()), f"{section}: nothing commented out"
    if "runs/" in code:
        assert QUICKSTART_POLICY in code, f"{section}: reads a run folder the test cannot stand in for"
        code = code.replace(QUICKSTART_POLICY, request.getfixturevalue("trained_policy"))
    exec(compile(code, f"README.md ({section})", "exec"), {})
    printed = capsys.readouterr().out.splitlines()
    expected = expected_prints(code)
    shown = [line for line in printed if line.startswith(("torch.Size", "tensor("))]
    assert len(shown) == len(expected) and all(line in options for line, options in zip(shown, expected)), \
        (shown, expected)
