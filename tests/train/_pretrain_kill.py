"""Run ``worldagen pretrain ARGS...`` and SIGKILL this very process at a chosen point.

Not a test module: ``tests/train/test_pretrain_kill.py`` starts it as
``python _pretrain_kill.py POINT STEP ARGS...``. The points patch the
toolkit's own functions, so the kill lands exactly inside the window named:

* ``after_optim_step``: right after the optimiser applied step ``STEP``
  (its loss record may or may not be written, no checkpoint of it).
* ``after_checkpoint``: right after the checkpoint of step ``STEP`` is complete.
* ``mid_checkpoint``: while the checkpoint of step ``STEP`` is written (its
  model file is on disk under the temporary name, its training state is not).
* ``before_pointer``: the checkpoint of step ``STEP`` is renamed into place but
  ``checkpoints/last`` still points at the previous one.
"""

import os
import signal
import sys

import torch


def die() -> None:
    sys.stdout.flush()
    os.kill(os.getpid(), signal.SIGKILL)


def install(point: str, step: int) -> None:
    from worldagen_rl.train import checkpoint, pretrain

    if point == "after_optim_step":
        real_step = torch.optim.AdamW.step
        calls = [0]

        def step_then_die(self, *args, **kwargs):
            out = real_step(self, *args, **kwargs)
            calls[0] += 1
            if calls[0] == step:
                die()
            return out

        torch.optim.AdamW.step = step_then_die
    elif point == "after_checkpoint":
        real_save = pretrain.save_checkpoint

        def save_then_die(*args, **kwargs):
            out = real_save(*args, **kwargs)
            if kwargs["step"] == step:
                die()
            return out

        pretrain.save_checkpoint = save_then_die
    elif point == "mid_checkpoint":
        real_write = checkpoint._write_bytes

        def write_bytes(path, data):
            if path.name == "tensors.safetensors" and f".step-{step:06d}.tmp" in str(path):
                die()
            return real_write(path, data)

        checkpoint._write_bytes = write_bytes
    elif point == "before_pointer":
        real_replace = os.replace

        def replace(src, dst):
            if os.path.basename(str(dst)) == "last" and (checkpoint.Path(dst).parent / f"step-{step:06d}").is_dir():
                die()
            return real_replace(src, dst)

        checkpoint.os.replace = replace
    else:
        raise SystemExit(f"unknown kill point {point!r}")


if __name__ == "__main__":
    point, step, *args = sys.argv[1:]
    install(point, int(step))
    from worldagen_rl.cli import main

    sys.exit(main(["pretrain", *args]))
