"""Sharing on the Hugging Face Hub: a model card's front matter, a folder's upload, a snapshot's download.

The policy (:meth:`~worldagen_rl.policy.WorldAgenPolicy.push_to_hub`,
:meth:`~worldagen_rl.policy.WorldAgenPolicy.from_pretrained` of ``"user/repo"``)
and its adapters (:func:`~worldagen_rl.models.adapters.push_adapter`) go through
these few calls of ``huggingface_hub``; what a folder holds and how it is checked
is theirs. The folder is uploaded as it was written, one commit that also deletes
whatever else the repository held (so a repository is exactly one folder), and a
download resolves the revision to a commit, whose sha is the snapshot's name.

``huggingface_hub``'s ``ModelHubMixin`` is not used: its ``from_pretrained``
reads ``config.json`` as the class's ``__init__`` keywords (ours is the model's
config: its ``text_encoder`` would arrive as the policy's text encoder), its
``__new__`` records the ``__init__`` arguments that are JSON as a config of its
own, and its ``push_to_hub`` re-saves the object from memory, which would drop a
checkpoint's card figures.

Examples:
    >>> is_repo_id("user/lift-policy"), is_repo_id("runs/lift/checkpoints/best"), is_repo_id("/abs/x")
    (True, False, False)
    >>> print(front_matter({"license": "mit", "tags": ["robotics"]}, "# body"))
    ---
    license: mit
    tags:
    - robotics
    ---
    # body
"""

from __future__ import annotations

import logging
import os
import re
import shutil
from dataclasses import dataclass
from pathlib import Path

from huggingface_hub import CardData, HfApi, snapshot_download
from huggingface_hub.errors import HFValidationError, HfHubHTTPError, LocalEntryNotFoundError, OfflineModeIsEnabled

from worldagen_rl.errors import CheckpointError

__all__ = ["DEFAULT_LICENSE", "LIBRARY_NAME", "HubSource", "download", "front_matter", "is_repo_id", "stage",
           "tag", "upload"]

log = logging.getLogger(__name__)

#: the card's ``library_name``
LIBRARY_NAME = "worldagen_rl"
#: the license a card gives when none is asked for: the toolkit's own (pyproject.toml)
DEFAULT_LICENSE = "mit"
#: ``user/repo``: the only form of a Hub id a policy source takes (a path has more parts, or starts with . or /)
_REPO_ID = re.compile(r"[A-Za-z0-9][\w.-]*/[A-Za-z0-9][\w.-]*")
_COMMIT = re.compile(r"[0-9a-f]{40}")


@dataclass(frozen=True)
class HubSource:
    """Where a folder came from on the Hub: the repository and the commit it was read at."""

    repo_id: str
    revision: str  # a commit sha (40 hex)

    def __str__(self) -> str:
        return f"{self.repo_id}@{self.revision}"


def is_repo_id(source: str | Path) -> bool:
    """Whether ``source`` reads as a Hub repository id ``user/repo`` (whether or not a folder of that name exists)."""
    return isinstance(source, str) and _REPO_ID.fullmatch(source) is not None


def tag(name: str) -> str:
    """A Hub tag of an env name: lower case, ``/`` and other signs as ``-``.

    Examples:
        >>> tag("robosuite/Lift"), tag("gym/FetchReach-v4")
        ('robosuite-lift', 'gym-fetchreach-v4')
    """
    return re.sub(r"[^a-z0-9.]+", "-", name.lower()).strip("-")


def front_matter(metadata: dict, body: str) -> str:
    """A card: ``metadata`` as the Hub's YAML front matter, then ``body`` (rendered by ``huggingface_hub``)."""
    return f"---\n{CardData(**metadata).to_yaml()}\n---\n{body}" if metadata else body


def stage(files: dict[str, Path], folder: str | Path) -> Path:
    """Lay ``{path in folder: source file}`` out in ``folder`` (hard links where the disk allows, else copies)."""
    folder = Path(folder)
    for name, source in files.items():
        target = folder / name
        target.parent.mkdir(parents=True, exist_ok=True)
        try:
            os.link(source, target)
        except OSError:
            shutil.copyfile(source, target)
    return folder


def upload(folder: str | Path, repo_id: str, *, branch: str | None = None, commit_message: str | None = None,
           private: bool | None = None, token: str | None = None, create_pr: bool = False):
    """Make the repository ``repo_id`` hold exactly ``folder``: one commit adding its files, deleting the others.

    The repository is created where it does not exist. Returns ``huggingface_hub``'s
    ``CommitInfo`` (``.oid`` is the commit's sha: load that revision to get this folder back).
    """
    api = HfApi(token=token)
    repo_id = api.create_repo(repo_id=repo_id, private=private, exist_ok=True).repo_id
    return api.upload_folder(repo_id=repo_id, folder_path=str(folder), revision=branch, create_pr=create_pr,
                             commit_message=commit_message or f"Upload {Path(folder).name} with {LIBRARY_NAME}",
                             delete_patterns="*")


def download(repo_id: str, *, revision: str | None = None, cache_dir: str | Path | None = None,
             token: str | None = None) -> tuple[Path, HubSource]:
    """The snapshot of ``repo_id`` at ``revision`` (``None``: ``main``), fetched into the Hub cache if not there.

    With ``HF_HUB_OFFLINE=1`` only the cache (``HF_HUB_CACHE`` or ``cache_dir``) is read.
    A revision that is not a commit sha (a branch, a tag, ``None``) is resolved, and the
    commit it gave is logged: pass it as ``revision`` to load the same folder again.

    Raises:
        CheckpointError: one line naming the repository and revision that could not be had.
    """
    try:
        folder = Path(snapshot_download(repo_id, revision=revision, cache_dir=cache_dir, token=token))
    except (HfHubHTTPError, LocalEntryNotFoundError, OfflineModeIsEnabled, HFValidationError, OSError) as err:
        first = str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__
        raise CheckpointError(f"{repo_id}: no policy folder at revision {revision or 'main'} on the Hub or in its "
                              f"cache ({type(err).__name__}: {first})") from None
    source = HubSource(repo_id, folder.name)
    if revision is None or _COMMIT.fullmatch(revision) is None:
        log.warning("%s: %s resolved to commit %s; pass revision=%r to load this folder again",
                    repo_id, revision or "main", source.revision, source.revision)
    return folder, source
