"""Pretraining: store -> window sampler -> TrajectoryUnits -> WorldAgen -> WorldAgenLoss.

AdamW with a cosine schedule after a linear warm-up, gradient clipping,
optional bf16 autocast and ``torch.compile`` on a GPU, TorchRL loggers, a
tqdm bar, atomic checkpoints every ``train.checkpoint_every`` steps and at
the end, exact resume (``train.resume=true``), and a PNG of the loss curves.
Under ``torchrun`` it trains with DDP (gloo on CPU, NCCL on GPU); only rank 0
writes.

With ``train.eval_every > 0`` (LeRobot's ``eval_freq``) the current weights
are evaluated in the recipe's env every that many steps, on
``train.eval_episodes`` episodes per task from the eval seeds
(:func:`~worldagen_rl.train.evaluate.evaluate_during_training`, RNGs left
untouched, so the losses are those of a run without it). The success rate and
its interval go to the logger (``eval/success``, ``eval/success_low``,
``eval/success_high``, ``eval/episode_length``); a checkpoint is written at
that step with its figures in ``eval.json``, and ``checkpoints/best`` points at
the best one so far (ties: the later step), across resumes. Under DDP rank 0
evaluates while the others wait; under FSDP it is refused. On a store whose env
cannot be built here (CALVIN, LIBERO not installed) it is skipped, said once.
"""

from __future__ import annotations

import json
import math
import os
import time
import warnings
from pathlib import Path

import torch
from tqdm.auto import tqdm

from worldagen_rl.data.store import StoreError, TrajectoryStore, exclusive_lock
from worldagen_rl.errors import NonFiniteLossError, WriteError
from worldagen_rl.acting.run_folder import BEST, best_checkpoint, latest_checkpoint
from worldagen_rl.io import ignore_file_size_signal, write_atomic
from worldagen_rl.recipe import Recipe, RecipeError, check_device, check_store, check_writable, save_recipe
from worldagen_rl.train import distributed
from worldagen_rl.train.checkpoint import (
    CheckpointError,
    load_checkpoint,
    load_model_state,
    mark_best,
    save_checkpoint,
    set_rng_state,
)
from worldagen_rl.train.throughput import Throughput, peak_flops, train_flops_per_unit


def cosine_with_warmup(warmup: int, total: int, min_ratio: float):
    """The learning-rate multiplier at each step: linear warm-up, then cosine.

    The warm-up starts at ``1 / (warmup + 1)``, never at zero, so that the
    first step changes the weights (the authors' schedule starts at zero).

    Examples:
        >>> f = cosine_with_warmup(2, 10, 0.1)
        >>> [round(f(s), 3) for s in (0, 1, 2, 10)]
        [0.333, 0.667, 1.0, 0.1]
    """

    def factor(step: int) -> float:
        if step < warmup:
            return (step + 1) / (warmup + 1)
        progress = min(1.0, (step - warmup) / max(1, total - warmup))
        return min_ratio + (1 - min_ratio) * 0.5 * (1 + math.cos(math.pi * progress))

    return factor


def read_records(path: str | Path) -> list[dict]:
    """The records of a run's ``losses.jsonl``.

    A last line cut short (a run killed while appending it) is dropped: the
    resumed run logs that step again. Any other unreadable line is an error.

    Raises:
        CheckpointError: naming the file and the line, for a damaged line before the last.

    Examples:
        >>> import tempfile
        >>> path = Path(tempfile.mkdtemp()) / "losses.jsonl"
        >>> _ = path.write_text('{"step": 1, "loss_arm": 0.5}\\n{"step": 2, "loss_a')
        >>> read_records(path)
        [{'step': 1, 'loss_arm': 0.5}]
    """
    lines = Path(path).read_text().splitlines()
    records = []
    for number, line in enumerate(lines, 1):
        if not line.strip():
            continue
        try:
            records.append(json.loads(line))
        except json.JSONDecodeError as err:
            if number == len(lines):
                break
            raise CheckpointError(f"{path}: line {number} is not a JSON record ({err})") from None
    return records


def plot_losses(records: list[dict], path: Path) -> None:
    """A PNG of every logged ``loss_*`` term against the step."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    keys = sorted({k for r in records for k in r if k.startswith("loss_")})
    fig, ax = plt.subplots(figsize=(6, 4))
    for key in keys:
        steps = [r["step"] for r in records if key in r]
        ax.plot(steps, [r[key] for r in records if key in r], label=key)
    ax.set_yscale("log")
    ax.set_xlabel("optimiser step")
    ax.set_ylabel("loss (weighted)")
    ax.legend()
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


#: the figures of an evaluation during training, inside its checkpoint
EVAL_JSON = "eval.json"


def _evaluates(cfg: Recipe, rank: int) -> bool:
    """Whether this run evaluates during training (``train.eval_every``); says once why not."""
    if not cfg.train.eval_every:
        return False
    from worldagen_rl.train.evaluate import unbuildable_env

    problem = unbuildable_env(cfg)
    if problem is not None:
        if rank == 0:
            tqdm.write(f"pretrain: train.eval_every={cfg.train.eval_every}: no evaluation during training, {problem}")
        return False
    return True


def _best_success(out: Path, start: int) -> float | None:
    """The success rate of ``checkpoints/best`` (a resumed run keeps beating it), or ``None``."""
    ckpt = best_checkpoint(out)
    if ckpt is None:
        return None
    try:
        figures = json.loads((ckpt / EVAL_JSON).read_text())
        step, success = int(figures["step"]), float(figures["success"])
    except (OSError, json.JSONDecodeError, KeyError, TypeError, ValueError) as err:
        raise CheckpointError(f"{ckpt / EVAL_JSON}: unreadable evaluation of the best checkpoint ({err})") from None
    return success if step <= start else None


#: the run folder's record of the data it trains on (:func:`check_same_data`)
DATA_JSON = "data.json"


def refuse_rerun(out: Path) -> None:
    """A :class:`RecipeError` if ``out`` holds a run's checkpoints: a new run there would overwrite them.

    A plain run (``train.resume=false``) starts from step 0, so in a folder
    that holds a run it would replace that run's ``losses.jsonl`` and, one by
    one, its checkpoints, leaving two runs mixed. It is refused rather than
    given a new numbered folder, because ``out_dir`` names the run for every
    later command (``eval``, ``ttt``, ``checkpoints/best``): a run moved to
    ``out_dir-2`` would be one those commands never read. A folder where a run
    died before its first checkpoint holds nothing finished and is started over.

    Examples:
        >>> import tempfile
        >>> run = Path(tempfile.mkdtemp())
        >>> refuse_rerun(run)  # nothing there yet
        >>> (run / "checkpoints" / "step-000004").mkdir(parents=True)
        >>> try:
        ...     refuse_rerun(run)
        ... except RecipeError as err:
        ...     print(str(err).replace(str(run), "RUN"))  # doctest: +NORMALIZE_WHITESPACE
        recipe: out_dir: RUN holds a run already (checkpoints up to step-000004), which a new run would overwrite;
        set train.resume=true to go on with it, or give another out_dir
    """
    folder = out / "checkpoints"
    steps = sorted(p.name for p in folder.glob("step-*") if p.is_dir()) if folder.is_dir() else []
    if steps:
        raise RecipeError(f"recipe: out_dir: {out} holds a run already (checkpoints up to {steps[-1]}), which a new "
                          "run would overwrite; set train.resume=true to go on with it, or give another out_dir")


def check_same_data(out: Path, stores: list[TrajectoryStore]) -> None:
    """A resumed run reads the data it started from: each store's episodes and statistics as ``data.json`` has them.

    A store that grew since would move the normalisation statistics under a
    half-trained model; one whose episodes changed would mix two datasets in
    one run. A run from before the runs kept ``data.json`` is resumed with a
    one-line notice (its record is written now).

    Raises:
        RecipeError: naming the store and what changed.
    """
    file = out / DATA_JSON
    if not file.is_file():
        warnings.warn(f"{file}: missing (a run from before runs recorded their data): resuming without checking "
                      "that the stores are those it started from, and recording them now", stacklevel=2)
        return
    try:
        recorded = json.loads(file.read_text())["stores"]
        recorded = [r for r in recorded if isinstance(r, dict)]
    except (OSError, ValueError, KeyError, TypeError) as err:
        raise CheckpointError(f"{file}: unreadable record of the run's data ({err})") from None
    fix = "put the store back as it was, or train a new run in another out_dir"
    if len(recorded) != len(stores):
        raise RecipeError(f"recipe: train.resume: the run {out} started from {len(recorded)} stores, the recipe "
                          f"gives {len(stores)}; {fix}")
    for record, store in zip(recorded, stores):
        changed = store.changes_since(record)
        if changed:
            raise RecipeError(f"recipe: train.resume: {changed}, since the run {out} started from it; {fix}")


def pretrain(cfg: Recipe, *, stop_after: int | None = None, progress: bool = True) -> dict:
    """Run (or resume) pretraining as the recipe says.

    Every check comes before any file is written: the stores (every file's
    checksum, and for a resume the episodes and statistics the run started
    from), the folder (a plain run into one that holds a run is refused, see
    :func:`refuse_rerun`), and for a resume its checkpoint, loaded into the
    model. Only then are ``recipe.json``, ``data.json`` and ``losses.jsonl``
    written.

    Args:
        cfg: a recipe from :func:`worldagen_rl.recipe.load_recipe`.
        stop_after: stop (without a final checkpoint) after this many steps of
            this call; used by tests that simulate a killed run.
        progress: show a tqdm bar.

    Returns:
        a summary: final losses, steps, units/s, peak memory, run folder.

    Raises:
        CheckpointError: another process is training in ``out_dir`` (its pid named).
        RecipeError: a bad recipe, store or folder (one line, before any work), or
            a non-finite value sampled from a store.
        WriteError: the disk refused a file (full, a file-size limit); the
            files written before it are left whole.
    """
    from worldagen_rl.train.factory import check_stores

    ignore_file_size_signal()  # a file-size limit then fails the write, which is said in one line
    check_store(cfg, "recipe")
    check_device(cfg, "recipe")
    check_writable(cfg, ["out_dir"], "recipe")
    out = Path(cfg.out_dir)
    if not cfg.train.resume:
        refuse_rerun(out)  # before the checksums: cheap
    # every file's checksum now, whatever the store remembers (a run reads only sampled windows after this,
    # checked for finite values), then the stores against the recipe: before any work
    stores = check_stores(cfg, fresh=True)
    if cfg.train.resume and _resumes(out):
        check_same_data(out, stores)
    rank, world = distributed.init_distributed()
    if world > 1 and cfg.train.distributed == "fsdp" and cfg.train.eval_every:
        raise RecipeError("recipe: train.eval_every: evaluation during training needs the whole model on one rank, "
                          "not under train.distributed=fsdp; set train.eval_every=0 and run `worldagen eval`")
    lock = None
    if rank == 0:
        out.mkdir(parents=True, exist_ok=True)
        # one run per folder: a second would interleave its loss records and checkpoints with ours
        lock = exclusive_lock(out, f"the run folder {out}", error=CheckpointError)
    try:
        if rank == 0 and not cfg.train.resume:
            refuse_rerun(out)  # again under the lock: a run may have finished there since
        return _pretrain(cfg, rank, world, out, stores, stop_after=stop_after, progress=progress)
    except (OSError, RuntimeError) as err:
        number = WriteError.no_room(err)
        if number is None:
            raise
        raise WriteError(f"{getattr(err, 'filename', None) or out}: cannot be written ({os.strerror(number)}); "
                         f"what {out} held before is left as it was") from None
    finally:
        if lock is not None:
            os.close(lock)


def _resumes(out: Path) -> bool:
    """Whether a resume in ``out`` goes on from a checkpoint (a broken pointer is the loader's to name)."""
    try:
        return latest_checkpoint(out) is not None
    except CheckpointError:
        return False


def _pretrain(cfg: Recipe, rank: int, world: int, out: Path, stores: list, *, stop_after: int | None,
              progress: bool) -> dict:
    from worldagen_rl.train.factory import build_training

    if cfg.train.threads:
        torch.set_num_threads(cfg.train.threads)
    torch.manual_seed(cfg.train.seed + rank)
    parts = build_training(cfg)
    model, loss_fn = parts.model, parts.loss
    evaluating = _evaluates(cfg, rank)
    best = None  # the success rate of checkpoints/best
    device = torch.device(cfg.train.device)
    model.to(device)
    fsdp = world > 1 and cfg.train.distributed == "fsdp"
    if fsdp:  # before the optimiser: it must hold the sharded parameters
        distributed.shard_model(model, device)
    named = [(n, p) for n, p in model.named_parameters() if p.requires_grad]
    names = [n for n, _ in named]
    params = [p for _, p in named]
    optimizer = torch.optim.AdamW(params, lr=cfg.optim.lr, weight_decay=cfg.optim.weight_decay)
    scheduler = torch.optim.lr_scheduler.LambdaLR(
        optimizer, cosine_with_warmup(cfg.optim.warmup_steps, cfg.train.steps, cfg.optim.min_lr_ratio)
    )
    start = 0
    records: list[dict] = []
    history_file = out / "losses.jsonl"
    data_file = out / DATA_JSON
    if cfg.train.resume:
        ckpt = latest_checkpoint(out)
        if ckpt is not None:
            # a sharded model takes the full state dicts through FSDP's loaders below
            state = load_checkpoint(ckpt, model=None if fsdp else model, scheduler=scheduler, restore_rng=True)
            saved_optimizer = state.get("optimizer")
            if fsdp:
                distributed.load_full_state(
                    model, optimizer, load_model_state(ckpt),
                    distributed.optimizer_state_by_name(saved_optimizer, names) if saved_optimizer else None,
                )
            elif saved_optimizer is not None:  # an FSDP run's is keyed by parameter name
                optimizer.load_state_dict(distributed.optimizer_state_by_index(saved_optimizer, names))
            start = state["step"]
            saved_rng = (state.get("extra") or {}).get("rank_rng")
            if world > 1 and saved_rng and len(saved_rng) == world:
                set_rng_state(saved_rng[rank])  # each rank draws on as in the uninterrupted run
            elif rank:  # a checkpoint of another world size: a stream of its own per rank
                torch.manual_seed(cfg.train.seed + rank + start)
        if history_file.exists():  # keep only what the checkpoint covers
            records = [r for r in read_records(history_file) if r["step"] <= start]
        best = _best_success(out, start)
    if rank == 0:
        # every check has passed: only now does the run folder change
        if not cfg.train.resume:
            (out / "checkpoints" / BEST).unlink(missing_ok=True)  # a pointer left by a run without checkpoints
        save_recipe(cfg, out / "recipe.json")
        if start == 0 or not data_file.is_file():  # what the run reads, for its resumes to be checked against
            write_atomic(data_file, json.dumps({"stores": [s.content_record() for s in stores]}, indent=1))
        # atomically: a kill during this rewrite must not lose the records of a resumed run
        write_atomic(history_file, "".join(json.dumps(r) + "\n" for r in records))
    train_module = loss_fn
    if world > 1 and not fsdp:
        train_module = torch.nn.parallel.DistributedDataParallel(loss_fn)
    step_fn = torch.compile(train_module) if cfg.train.compile else train_module
    logger = parts.make_logger(out) if rank == 0 else None
    autocast = torch.autocast(device.type, dtype=torch.bfloat16, enabled=cfg.train.bf16)
    # nanoGPT's MFU: counted training FLOPs per unit x units/s (all ranks) over every rank's peak
    # measured here, on the threads and in the dtype the steps below run with
    peak, peak_source = peak_flops(device, bf16=cfg.train.bf16, override=cfg.train.peak_flops)
    meter = Throughput(train_flops_per_unit(model.config), peak * world if peak else None)
    said_raised = False

    model.train()
    bad_steps = 0
    units_seen = 0
    t0 = time.perf_counter()
    bar = tqdm(
        total=cfg.train.steps, initial=start, desc="pretrain", unit="step", disable=not progress or rank != 0,
        dynamic_ncols=True,
    )
    last = {}
    step = start
    done_here = 0
    while step < cfg.train.steps:
        try:
            batch = parts.next_batch().to(device)
        except StoreError as err:  # a value that went bad on disk after the run's checksums
            raise RecipeError(f"recipe: data.store: {err}") from None
        with autocast:
            losses = step_fn(batch)
        terms = {k: v for k, v in losses.items() if k.startswith("loss_")}
        total = sum(terms.values())
        # all ranks step or skip together: one skipping alone would hang the others' all-reduce
        if not distributed.all_finite(total, world):
            bad = [k for k, v in terms.items() if not torch.isfinite(v)] or ["a loss on another rank"]
            bad_steps += 1
            optimizer.zero_grad(set_to_none=True)
            tqdm.write(f"step {step}: non-finite {', '.join(bad)}; step skipped ({bad_steps}/{cfg.train.max_bad_steps})")
            if bad_steps >= cfg.train.max_bad_steps:
                raise NonFiniteLossError(
                    f"step {step}: {', '.join(bad)} non-finite in {bad_steps} steps; stopped, last good "
                    f"checkpoint left as it was"
                )
            continue
        optimizer.zero_grad(set_to_none=True)
        total.backward()
        grad_norm = distributed.local_value(torch.nn.utils.clip_grad_norm_(params, cfg.optim.clip_grad))
        optimizer.step()
        scheduler.step()
        step += 1
        done_here += 1
        units_seen += batch.batch_size[0] * cfg.model.units * world
        logging = step % cfg.train.log_every == 0 or step == cfg.train.steps
        if logging or done_here == stop_after:  # read back only when shown: .item() waits for the device
            last = {k: v.item() for k, v in terms.items()}
            rates = meter(units_seen, time.perf_counter() - t0)
            if meter.raised and not said_raised and progress and rank == 0:
                said_raised = True
                tqdm.write(f"pretrain: this run computes faster than its peak ({peak_source}, {peak:.3g} FLOP/s), "
                           "so MFU is measured against the run's own best rate")
            shown = {"units_s": f"{rates['units_per_s']:.0f}"}
            shown.update({"mfu": f"{rates['mfu']:.1%}"} if "mfu" in rates else {})
            bar.set_postfix(loss_arm=f"{last.get('loss_arm', 0):.4f}", **shown)
        if rank == 0 and logging:
            record = {"step": step, **last, "lr": scheduler.get_last_lr()[0], "grad_norm": grad_norm.item()}
            records.append(record)
            try:
                with open(history_file, "a") as f:
                    f.write(json.dumps(record) + "\n")
            except OSError as err:  # a failed write() names no file: this one (a torn line is dropped on resume)
                raise OSError(err.errno, err.strerror, str(history_file)) from None
            if logger is not None:
                for key, value in record.items():
                    if key != "step":
                        logger.log_scalar(key, value, step=step)
                for key, value in rates.items():
                    logger.log_scalar(f"train/{key}", value, step=step)
        bar.update(1)
        eval_step = evaluating and step % cfg.train.eval_every == 0
        figures = None
        if eval_step:
            if rank == 0:
                figures = _evaluate(cfg, parts, step, logger, best, progress)
            if world > 1:
                torch.distributed.barrier()  # the other ranks wait for rank 0's evaluation
        if step % cfg.train.checkpoint_every == 0 or step == cfg.train.steps or eval_step:
            # under FSDP every rank gathers the full state (a collective); rank 0 writes it
            model_state, optimizer_state = distributed.full_state(model, optimizer) if fsdp else (None, None)
            rank_rng = distributed.gather_rng_states(world)  # a collective too
            if rank == 0:
                # every checkpoint is a policy folder (config, stats, vocabulary, recipe, card)
                files = parts.policy.metadata_files(step=step, figures=figures)
                if figures is not None:
                    files[EVAL_JSON] = {"step": step, **figures}
                ckpt = save_checkpoint(
                    out, step=step, model=model, optimizer=optimizer, scheduler=scheduler, files=files,
                    model_state=model_state, optimizer_state=optimizer_state,
                    extra={"rank_rng": rank_rng} if rank_rng else None,
                )
                if figures is not None and (best is None or figures["success"] >= best):
                    mark_best(ckpt)
                    best = figures["success"]
        if stop_after is not None and done_here >= stop_after:
            break
    bar.close()
    elapsed = time.perf_counter() - t0
    summary = {
        "steps": step,
        "losses": last,
        "units_per_s": units_seen / elapsed if elapsed > 0 else 0.0,
        **({"mfu": meter(units_seen, elapsed)["mfu"]} if meter.peak else {}),
        "seconds": elapsed,
        "run": str(out),
    }
    if rank == 0 and step == cfg.train.steps and records:
        plot_losses(records, out / "losses.png")
    if world > 1:
        torch.distributed.barrier()
    return summary


def _evaluate(cfg: Recipe, parts, step: int, logger, best: float | None, progress: bool) -> dict:
    """Evaluate the current weights, log the figures, say them in one line; returns them."""
    from worldagen_rl.train.evaluate import evaluate_during_training

    threads = torch.get_num_threads()
    try:
        figures = evaluate_during_training(cfg, parts, cfg.train.eval_episodes)
    finally:
        # closing the evaluation's env hands its workers' threads to this process (TorchRL's
        # BatchedEnvBase.close: train.threads=1 became 2); the steps after it must run on the same
        # threads, since a reduction split over more threads rounds differently
        torch.set_num_threads(threads)
    if logger is not None:
        for key in ("success", "success_low", "success_high", "episode_length"):
            logger.log_scalar(f"eval/{key}", figures[key], step=step)
    if progress:
        better = best is None or figures["success"] >= best
        tqdm.write(f"step {step}: eval success {100 * figures['success']:.1f}% [{100 * figures['success_low']:.1f}, "
                   f"{100 * figures['success_high']:.1f}] over {figures['episodes']} episodes"
                   + (" (best so far)" if better else ""))
    return figures


__all__ = ["NonFiniteLossError", "RecipeError", "cosine_with_warmup", "plot_losses", "pretrain", "read_records"]
