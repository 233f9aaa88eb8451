"""What ``ttt.trigger=auto`` decides in each scene of a recipe, without adapting: the shift detector's score
on the scene's probe episodes against the threshold calibrated on unshifted validation episodes.

Where auto fires, an auto run adapts exactly as an ``always`` run does (same exploration seeds, same adapter,
same evaluation episodes: measured identical on Lift-0-light0p493-seed0); where it does not, its figures are
the ones before TTT. This script measures the decision alone, for scenes whose always run exists.

    MUJOCO_GL=egl python docs/results/ttt_lift_1000/auto_decisions.py recipes/lift/ttt_quickstart.yaml \
        eval.policy=POLICY out_dir=OUT/ttt_ablations/trigger/auto ttt.trigger=auto

writes ``OUT/ttt_ablations/trigger/auto/ttt/auto_decisions.json`` (a row per scene).
"""

import json
import sys

from worldagen_rl.envs.shifts import make_shift
from worldagen_rl.recipe import load_recipe
from worldagen_rl.ttt.loop import detect_scene
from worldagen_rl.ttt.parts import ttt_parts
from worldagen_rl.ttt.settings import TTTSettings, scene_name


def main(recipe: str, overrides: list[str]) -> list[dict]:
    from pathlib import Path

    cfg = load_recipe(recipe, overrides)
    settings = TTTSettings.from_recipe(cfg)
    parts = ttt_parts(cfg)
    out = Path(cfg.out_dir) / "ttt"
    out.mkdir(parents=True, exist_ok=True)
    detectors, rows = {}, []
    for task in parts.tasks:
        for index, spec in enumerate(settings.scenes):
            for seed in settings.seeds:
                scene = make_shift(dict(spec), seed=seed)
                shift = scene.values if scene is not None else {}
                detection = detect_scene(parts, settings, out, task, scene, seed, detectors)
                rows.append({"scene": scene_name(task, index, shift, seed), "shift": shift, "seed": seed, **detection})
                print(json.dumps(rows[-1]), file=sys.stderr, flush=True)
                (out / "auto_decisions.json").write_text(json.dumps(rows, indent=2))
    return rows


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2:])
