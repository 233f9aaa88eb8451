"""The package's error types: one base, re-exported where raised, exit codes from the class."""

import ast
import subprocess
import sys
from pathlib import Path

import pytest

from worldagen_rl import errors
from worldagen_rl.cli import main

# each error type and the module that raises it (and must still export it)
HOMES = {
    "RecipeError": "worldagen_rl.recipe",
    "StoreError": "worldagen_rl.data.store",
    "CheckpointError": "worldagen_rl.train.checkpoint",
    "AdapterError": "worldagen_rl.models.adapters",
    "DataFormatError": "worldagen_rl.data._canonical",
    "NonFiniteLossError": "worldagen_rl.train.pretrain",
    "SetupError": "worldagen_rl.data.lerobot",
    "StoreMismatchError": "worldagen_rl.data.convert",
    "UnmatchedEpisodesError": "worldagen_rl.acting.metrics",
    "WriteError": "worldagen_rl.data.store",
}


@pytest.mark.parametrize("name", sorted(HOMES))
def test_each_type_derives_from_the_base_and_is_re_exported(name):
    import importlib

    cls = getattr(errors, name)
    assert issubclass(cls, errors.WorldAgenError)
    assert getattr(importlib.import_module(HOMES[name]), name) is cls
    assert cls.exit_code in (1, 2)


def test_builtin_bases_are_kept():
    # code that catches ValueError / RuntimeError still catches these
    assert issubclass(errors.RecipeError, ValueError) and issubclass(errors.AdapterError, ValueError)
    assert issubclass(errors.StoreError, RuntimeError) and issubclass(errors.NonFiniteLossError, RuntimeError)


def test_errors_module_imports_nothing_of_the_package():
    tree = ast.parse(Path(errors.__file__).read_text())
    imported = [n.module for n in ast.walk(tree) if isinstance(n, ast.ImportFrom)] + [
        a.name for n in ast.walk(tree) if isinstance(n, ast.Import) for a in n.names
    ]
    assert not [m for m in imported if m and m.startswith("worldagen_rl")]
    proc = subprocess.run([sys.executable, "-c", "import sys, worldagen_rl.errors; "
                           "print(sorted(m for m in sys.modules if m.startswith('worldagen_rl')))"],
                          capture_output=True, text=True, check=True)
    assert proc.stdout.strip() == "['worldagen_rl', 'worldagen_rl.errors']"


@pytest.mark.parametrize("cls, code, prefix", [
    (errors.RecipeError, 2, "worldagen: boom.yaml: k: bad"),
    (errors.DataFormatError, 2, "worldagen: DataFormatError: boom.yaml: k: bad"),
    (errors.NonFiniteLossError, 1, "worldagen: NonFiniteLossError: boom.yaml: k: bad"),
    (errors.CheckpointError, 1, "worldagen: CheckpointError: boom.yaml: k: bad"),
    (errors.SetupError, 2, "worldagen: boom.yaml: k: bad"),
    (errors.StoreMismatchError, 2, "worldagen: StoreMismatchError: boom.yaml: k: bad"),
    (errors.WriteError, 2, "worldagen: boom.yaml: k: bad"),
])
def test_cli_catches_the_base_and_takes_the_exit_code_from_the_class(monkeypatch, capsys, cls, code, prefix):
    import worldagen_rl.cli as cli

    def fail(*args, **kwargs):
        raise cls("boom.yaml: k: bad")

    monkeypatch.setattr(cli, "_run_recipe_verb", fail)
    assert main(["pretrain", "logger.backend="]) == code
    assert capsys.readouterr().out.strip() == prefix


def test_the_cli_reads_the_class_not_the_name(monkeypatch, capsys):
    # a type the CLI has never heard of prints and exits as its class says; a foreign error that only
    # bears one of our names is not ours, so it is not turned into a one-line exit
    import worldagen_rl.cli as cli

    class ShiftError(errors.WorldAgenError):
        exit_code = 3

    class QuietError(errors.WorldAgenError):
        exit_code = 2
        named = False

    foreign = type("RecipeError", (ValueError,), {})

    def raising(cls):
        def fail(*args, **kwargs):
            raise cls("boom.yaml: k: bad")
        return fail

    for cls, code, line in [(ShiftError, 3, "worldagen: ShiftError: boom.yaml: k: bad"),
                            (QuietError, 2, "worldagen: boom.yaml: k: bad")]:
        monkeypatch.setattr(cli, "_run_recipe_verb", raising(cls))
        assert main(["pretrain", "logger.backend="]) == code
        assert capsys.readouterr().out.strip() == line
    monkeypatch.setattr(cli, "_run_recipe_verb", raising(foreign))
    with pytest.raises(foreign):
        main(["pretrain", "logger.backend="])
