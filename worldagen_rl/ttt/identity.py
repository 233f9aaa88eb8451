"""Which kept TTT result is which: what each is computed from, its key, and reading it back.

Runs of one policy and scenes share work through ``ttt.heldout_dir``: the
held-out episodes, each scene's figures before TTT (``before/``, keyed by
:func:`before_key`) and each scene's exploration, adaptation and figures after
(``adapted/``, keyed by :func:`adaptation_key`), so that ``never`` plays
nothing and ``auto`` only probes where ``always`` has already adapted.

A scene's adapter is saved as ``adapters/<scene>--<key12>.safetensors`` (``key12`` the
:func:`adaptation_key` of what made it, :func:`adapter_name`), bound to the policy's weights
digest, never over another adapter (:func:`save_adapter`); its file and sha256 are recorded in
the scene result.

Resuming: a scene's result file is written atomically (a temporary file
renamed into place) after its adapter and frame grid, so it exists exactly
when the scene is finished. A run that is killed and started again keeps
every finished scene as it is and recomputes only the others, which then
come out as in an uninterrupted run: each scene depends on its own seed
alone. Every kept result is keyed on the policy's weights digest and on
the settings it reads. Which results read a setting is declared once, on the
recipe field itself (``metadata=read_by(...)``, :func:`worldagen_rl.recipe.read_by`; a group's
field stands for each of its keys that declares none): :data:`READ_BY` and
:data:`DEPENDS_ON` are derived from it. A scene file of another policy, or written under other
settings that it depends on (rank, lr, eval.episodes, ...), is refused with a message naming the
file and the setting (:func:`read_scene`), and one of settings it never reads is kept. A scene
file from before results recorded their policy (``docs/results/ttt_lift``) is kept on its ``ttt``
settings with a one-line warning.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import os
import warnings
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import Any

from safetensors import SafetensorError, safe_open
from tqdm.auto import tqdm

from worldagen_rl.errors import AdapterError, CheckpointError, RecipeError
from worldagen_rl.io import json_digest, sha256_file, write_atomic
from worldagen_rl.models.adapters import AdapterManager
from worldagen_rl.recipe import KEPT_RESULTS, Recipe, load_recipe, recipe_dict
from worldagen_rl.ttt.adapt import AdaptationReport
from worldagen_rl.ttt.settings import TTTParts, TTTSettings

__all__ = [
    "ADDED", "DEPENDS_ON", "READ_BY", "adaptation_key", "adapter_name", "before_key", "calibration_key", "depends",
    "kept", "place_adapter", "read_scene", "recipe_values", "save_adapter", "scene_key", "scene_kinds", "scene_record",
    "shared_adaptation",
    "shared_before",
]


def _leaves(schema=Recipe, prefix: str = "", group: tuple[str, ...] = ()) -> Iterator[tuple[str, tuple, Any]]:
    """Every recipe key, the kept results that read it and its field: the field's ``read_by`` metadata, a group
    field's standing for those of its keys that declare none."""
    for f in dataclasses.fields(schema):
        kinds = tuple(f.metadata.get("read_by", group))
        if dataclasses.is_dataclass(f.default_factory):  # a group: Recipe.env, Recipe.ttt, ...
            yield from _leaves(f.default_factory, f"{prefix}{f.name}.", kinds)
        else:
            yield prefix + f.name, kinds, f


#: Each recipe key that kept TTT results are computed from, with those results (kinds of
#: :data:`~worldagen_rl.recipe.KEPT_RESULTS`): the scene results (``scenes/``), the figures before TTT shared
#: between runs (``<heldout_dir>/before``), a scene's exploration, adaptation and figures after
#: (``<heldout_dir>/adapted``), the adapters' names, a run's calibration (``calibration.json``). Derived from
#: the recipe fields' ``read_by`` metadata, never written by hand. Every kept result is also keyed on its scene
#: (its file's name) and on the policy's weights digest; a setting it does not list never invalidates it.
READ_BY: dict[str, tuple[str, ...]] = {key: kinds for key, kinds, _ in _leaves() if kinds}
#: settings newer than the kept results (``read_by(..., added=True)``), with their defaults: at the default they
#: enter no key
ADDED: dict[str, Any] = {key: f.default for key, _, f in _leaves() if f.metadata.get("added")}


def _at_added_default(key: str, value) -> bool:
    """Whether ``key`` is a setting newer than the kept results, left at its default (it then enters no key)."""
    return key in ADDED and value == ADDED[key]


#: :data:`READ_BY` turned round: the keys each kind of kept result reads, in the recipe's order
DEPENDS_ON: dict[str, tuple[str, ...]] = {kind: tuple(k for k, kinds in READ_BY.items() if kind in kinds)
                                          for kind in KEPT_RESULTS}


def recipe_values(cfg) -> dict[str, Any]:
    """The recipe's values outside ``ttt`` that kept results read (:data:`READ_BY`), flat
    (``{"eval.episodes": 50, ...}``), without the :data:`ADDED` settings left at their defaults.

    Examples:
        >>> values = recipe_values(load_recipe(None, ["eval.episodes=3", "eval.workers=4"]))
        >>> values["eval.episodes"], "eval.workers" in values, "data.store" in values
        (3, False, False)
    """
    out = {}
    for group in sorted({key.partition(".")[0] for key in READ_BY if not key.startswith("ttt.")}):
        values = recipe_dict(getattr(cfg, group))
        out.update({f"{group}.{k}": v for k, v in values.items() if f"{group}.{k}" in READ_BY
                    and not _at_added_default(f"{group}.{k}", v)})
    return out


def depends(kinds: Sequence[str], settings: TTTSettings, recipe: dict[str, Any]) -> dict[str, Any]:
    """The settings a kept result of ``kinds`` (of :data:`~worldagen_rl.recipe.KEPT_RESULTS`) is computed from,
    by dotted key.

    ``ttt`` values are read from ``settings``, the others from ``recipe`` (:func:`recipe_values`; a key it does
    not hold, as in the loop's tests, is left out).

    Examples:
        >>> depends(["trigger", "detection"], TTTSettings(trigger="auto"), {})
        {'ttt.trigger': 'auto', 'ttt.detect_units': 4}
        >>> depends(["calibration"], TTTSettings(), {"eval.episodes": 3, "data.store": "x"})
        {'eval.episodes': 3, 'ttt.detect_units': 4}
    """
    unknown = [k for k in kinds if k not in DEPENDS_ON]
    if unknown:
        raise ValueError(f"depends: {unknown[0]!r} is not a kept result; expected some of {', '.join(DEPENDS_ON)}")
    out: dict[str, Any] = {}
    for key, read in READ_BY.items():
        if not any(kind in read for kind in kinds):
            continue
        if key.startswith("ttt."):
            value = getattr(settings, key.removeprefix("ttt."))
            if not _at_added_default(key, value):
                out[key] = value
        elif key in recipe:
            out[key] = recipe[key]
    return out
def scene_kinds(settings: TTTSettings) -> tuple[str, ...]:
    """What a scene result of this run depends on (kinds of :data:`DEPENDS_ON`): ``never`` neither explores nor
    adapts, ``online`` adapts on the evaluation episodes, ``auto`` also judges the scene first.

    Examples:
        >>> scene_kinds(TTTSettings(trigger="never")), scene_kinds(TTTSettings(online=True))
        (('before', 'trigger'), ('before', 'trigger', 'online'))
    """
    if settings.trigger == "never":
        return ("before", "trigger")
    kinds = ("before", "trigger", "online" if settings.online else "adaptation")
    return kinds + (("detection",) if settings.trigger == "auto" else ())


@functools.cache
def _defaults() -> dict[str, Any]:
    """Every dependency at its default: what a setting newer than a kept file was when the file was written."""
    return depends(KEPT_RESULTS, TTTSettings(), recipe_values(load_recipe(None)))


def scene_record(settings: TTTSettings, policy: str, recipe: dict[str, Any]) -> dict:
    """What a scene file records of what made it: the ``ttt`` settings it depends on and its identity (the
    policy's weights digest and the other recipe values it depends on)."""
    values = depends(scene_kinds(settings), settings, recipe)
    return {"settings": {k.removeprefix("ttt."): v for k, v in values.items() if k.startswith("ttt.")},
            "identity": {"policy": policy, "recipe": {k: v for k, v in values.items() if not k.startswith("ttt.")}}}


def read_scene(path: Path, settings: TTTSettings, *, policy: str | None = None,
               recipe: dict[str, Any] | None = None) -> dict | None:
    """The finished scene stored at ``path`` (``None`` if it is not there).

    Args:
        path: ``<out>/scenes/<scene>.json``.
        settings: this run's settings; the file must have been written under the same ones, where the
            scene depends on them (:func:`scene_kinds`).
        policy: this run's policy's weights digest; the file must have been written by the same policy.
            ``None``: not checked.
        recipe: this run's :func:`recipe_values`, checked as ``settings`` are. ``None``: not checked.

    A file written before scene results recorded their policy (``docs/results/ttt_lift``) is read with a
    one-line warning, on its ``ttt`` settings alone.

    Raises:
        CheckpointError: the file is not a scene result (truncated or altered); names the file.
        RecipeError: the file was written by another policy, or with other settings; names the file and the setting.

    Examples:
        >>> import tempfile
        >>> read_scene(Path(tempfile.mkdtemp()) / "Lift-0-mass2-seed0.json", TTTSettings()) is None
        True
    """
    if not path.is_file():
        return None
    try:
        saved = json.loads(path.read_text())
        recorded, result = dict(saved["settings"]), dict(saved["result"])
        identity = saved.get("identity")
        if identity is not None:
            identity = {"policy": str(identity["policy"]), "recipe": dict(identity["recipe"])}
        missing = sorted({"scene", "task", "shift", "seed", "mode", "before", "after", "explore_s", "adapt_s"}
                         - set(result))
        if missing:
            raise KeyError(", ".join(missing))
    except (OSError, json.JSONDecodeError, KeyError, TypeError, ValueError) as err:
        raise CheckpointError(f"{path}: not a TTT scene result ({type(err).__name__}: {err}); "
                              "delete it to run the scene again") from None
    if identity is None:
        warnings.warn(f"{path}: a scene result from before they recorded their policy; kept on its ttt settings "
                      "alone (its policy and env/eval settings cannot be checked)", stacklevel=2)
    elif policy is not None and identity["policy"] != policy:
        raise RecipeError(f"{path}: finished by the policy with weights sha256 {identity['policy'][:12]}, this run's "
                          f"policy is {policy[:12]}; use another out_dir")
    values = {f"ttt.{k}": v for k, v in recorded.items()} | (identity["recipe"] if identity else {})
    defaults = _defaults()
    for key, value in depends(scene_kinds(settings), settings, recipe or {}).items():
        if identity is None and not key.startswith("ttt."):
            continue  # not recorded
        # a setting newer than the file was at its default when the file was written
        was = values.get(key, defaults.get(key))
        if was != value:
            raise RecipeError(f"{path}: finished with {key}={was!r}, this run asks {key}={value!r}; use another "
                              "out_dir or the same settings")
    return result


def before_key(cfg, policy_digest: str) -> str:
    """What a scene's figures before TTT depend on (``DEPENDS_ON["before"]``) and the policy's weights digest,
    hashed: runs of the same policy, wherever its folder, share them; a policy retrained in place does not.

    Examples:
        >>> a, b = load_recipe(None), load_recipe(None, ["ttt.lr=0.1", "ttt.trigger=never", "eval.workers=4"])
        >>> before_key(a, "p") == before_key(b, "p"), before_key(a, "p") == before_key(load_recipe(None, ["eval.episodes=3"]), "p")
        (True, False)
        >>> before_key(a, "p") == before_key(a, "q")
        False
    """
    values = depends(["before"], TTTSettings.from_recipe(cfg), recipe_values(cfg))
    return json_digest({"policy": policy_digest, **values})[:12]


def adaptation_key(settings: TTTSettings, before: str, kind: str = "adaptation") -> str:
    """What a scene's adaptation gives depends on, hashed: the figures' own key (:func:`before_key`: the policy,
    the env, evaluation, the held-out data) and the ``ttt`` settings of ``DEPENDS_ON[kind]`` (``"adaptation"``:
    explore then adapt; ``"online"``). It keys the shared ``adapted/`` figures and names the scene's adapter.

    Examples:
        >>> s = lambda *o: TTTSettings.from_recipe(load_recipe(None, list(o)))
        >>> adaptation_key(s(), "k") == adaptation_key(s("ttt.trigger=auto", "ttt.seeds=[0,1]"), "k")
        True
        >>> adaptation_key(s(), "k") == adaptation_key(s("ttt.lr=0.001"), "k"), adaptation_key(s(), "k") == adaptation_key(s(), "j")
        (False, False)
    """
    return json_digest([before, depends([kind], settings, {})])[:12]


def calibration_key(policy: str, settings: TTTSettings, recipe: dict[str, Any]) -> str:
    """What a run's calibration of its shift detector depends on (``DEPENDS_ON["calibration"]``) and the
    policy's weights digest, hashed: it keys each task's entry of ``calibration.json``.

    Examples:
        >>> calibration_key("p", TTTSettings(), {}) == calibration_key("p", TTTSettings(lr=0.1), {})
        True
        >>> calibration_key("p", TTTSettings(), {}) == calibration_key("p", TTTSettings(detect_units=6), {})
        False
    """
    return json_digest({"policy": policy, **depends(["calibration"], settings, recipe)})[:12]


def scene_key(settings: TTTSettings, policy: str, before: str, recipe: dict[str, Any]) -> str:
    """What made a scene's adaptation in this run, hashed: the policy, the figures' settings (``before`` is the
    run's :func:`before_key`) and the adaptation's (:func:`adaptation_key`: explore then adapt, or online).
    It keys the shared ``adapted/`` figures and names the scene's adapter.

    Examples:
        >>> scene_key(TTTSettings(), "p", "k", {}) == scene_key(TTTSettings(seeds=[0, 1]), "p", "k", {})
        True
        >>> scene_key(TTTSettings(), "p", "k", {}) == scene_key(TTTSettings(online=True), "p", "k", {})
        False
    """
    base = json_digest({"policy": policy, "before": before, **depends(["before"], settings, recipe)})[:12]
    return adaptation_key(settings, base, "online" if settings.online else "adaptation")


def adapter_name(scene: str, key: str) -> str:
    """A scene's adapter (its file ``adapters/<name>.safetensors``): the scene and the 12-hex key of what made it
    (:func:`adaptation_key`), so that runs with other settings or another policy never share a file.

    Examples:
        >>> adapter_name("Lift-0-mass2-seed0", "0123456789ab")
        'Lift-0-mass2-seed0--0123456789ab'
    """
    return f"{scene}--{key}"


def save_adapter(manager: AdapterManager, name: str, path: Path, base_digest: str) -> tuple[str, str]:
    """Save adapter ``name`` to ``path``, bound to the policy ``base_digest``; a finished adapter is never replaced.

    The file is written beside ``path`` and linked into place only where ``path`` does not exist, so two runs
    never tear or replace one another's file. An existing ``path`` holding the same tensors, settings and binding
    is the same adapter (the same scene, policy and settings give the same weights) and is kept; with others it
    is another run's, and the run stops without touching it.

    Returns:
        ``(path, sha256)``: the file (as a string, what the scene result records) and its
        :func:`~worldagen_rl.io.sha256_file`.

    Raises:
        AdapterError: ``path`` holds another adapter; names the file and both digests.

    Examples:
        >>> import tempfile, torch
        >>> net = torch.nn.Module(); net.up_proj = torch.nn.Linear(2, 2)
        >>> adapters = AdapterManager(net, rank=1); adapters.add("s--k", seed=0)
        >>> path = Path(tempfile.mkdtemp()) / "adapters" / "s--k.safetensors"
        >>> file, digest = save_adapter(adapters, "s--k", path, "ab" * 32)
        >>> save_adapter(adapters, "s--k", path, "ab" * 32) == (file, digest)  # the same adapter: kept
        True
        >>> adapters.load(path, name="again", base_digest="cd" * 32)
        Traceback (most recent call last):
        ...
        worldagen_rl.errors.AdapterError: ...made on the policy with weights sha256 abababababab, not this one...
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    new = path.with_name(f".{path.name}.new")
    manager.save(name, new, peft=False, base_digest=base_digest)
    digest = _link_new(new, path)
    manager.save_peft(name, path.with_suffix(""))
    return str(path), digest


def place_adapter(data: bytes, peft: dict[str, bytes], path: Path) -> tuple[str, str]:
    """An adapter saved elsewhere (:func:`save_adapter` on a Ray worker, ``eval.backend=ray``), placed at ``path``
    by its bytes as :func:`save_adapter` places its own: never over another adapter.

    Args:
        data: the adapter file's bytes.
        peft: the files of its peft folder (``adapter_config.json``, ...), by name.

    Returns:
        ``(path, sha256)``, as :func:`save_adapter`.

    Raises:
        AdapterError: ``path`` holds another adapter.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    new = path.with_name(f".{path.name}.new")
    new.write_bytes(data)
    digest = _link_new(new, path)
    folder = path.with_suffix("")
    folder.mkdir(exist_ok=True)
    for file, content in peft.items():
        write_atomic(folder / file, content)
    return str(path), digest


def _link_new(new: Path, path: Path) -> str:
    """Link the adapter file ``new`` into place at ``path`` where there is none (then remove ``new``); an existing
    ``path`` must hold the same adapter. Returns ``path``'s sha256."""
    try:
        os.link(new, path)  # fails where path exists: the check and the write are one step
    except FileExistsError:
        # the header holds the tensors' digest, the settings and the binding (its key order varies from one
        # write to the next, so the files' bytes are compared through it)
        kept, made = _adapter_header(path), _adapter_header(new)
        if kept != made:
            raise AdapterError(
                f"{path}: a finished adapter of other weights (tensors sha256 {str(kept.get('sha256'))[:12]}, this "
                f"run's {made['sha256'][:12]}); an adapter is never overwritten: move the file away to adapt this "
                "scene again") from None
    finally:
        new.unlink(missing_ok=True)
    return sha256_file(path)


def _adapter_header(path: Path) -> dict:
    """An adapter file's header (``{}`` where it is not a safetensors file)."""
    try:
        with safe_open(str(path), framework="pt") as f:
            return dict(f.metadata() or {})
    except (SafetensorError, OSError):
        return {}


def kept(path: Path | None, compute: Callable[[], dict]) -> dict:
    """``compute()``'s JSON figures, read from ``path`` where another run left them, else computed and left
    there (atomically); ``path=None``: computed, not kept."""
    if path is None:
        return compute()
    if path.is_file():
        return json.loads(path.read_text())
    value = compute()
    path.parent.mkdir(parents=True, exist_ok=True)
    write_atomic(path, json.dumps(value, indent=2))
    return value


def shared_before(parts: TTTParts, scene: str, measure: Callable[[], dict]) -> dict:
    """The scene's figures before TTT: read from :attr:`TTTParts.before_dir` where another run of the same
    policy, scene and measurement settings left them, else measured (and left there)."""
    path = None if parts.before_dir is None else Path(parts.before_dir) / f"{scene}-{parts.before_key}.json"
    return kept(path, measure)


def shared_adaptation(parts: TTTParts, settings: TTTSettings, scene: str, key: str, compute: Callable[[], tuple],
                       progress: bool = False) -> tuple:
    """A scene's ``(after, report, adapter_file, adapter_sha256)``: read from ``<before_dir>/../adapted`` where
    another run of the same policy, scene and adaptation settings (``key``) left them (``ttt.trigger=auto`` where
    ``always`` already adapted), else explored, adapted and measured (and left there). Exploring and adapting a
    scene is seeded by the scene alone, so both runs would give the same figures; the adapter file and frame grid
    are the first run's."""
    path = None if parts.before_dir is None else Path(parts.before_dir).parent / "adapted" / f"{scene}-{key}.json"
    if progress and path is not None and path.is_file():
        tqdm.write(f"[ttt] {scene}: explored and adapted by an earlier run with the same settings, kept ({path})")

    def computed() -> dict:
        after, report, adapter_file, adapter_sha256 = compute()
        return {"after": after, "adaptation": report.to_dict(), "adapter_file": adapter_file,
                "adapter_sha256": adapter_sha256}

    found = kept(path, computed)
    return found["after"], AdaptationReport(**found["adaptation"]), found["adapter_file"], found.get("adapter_sha256")
