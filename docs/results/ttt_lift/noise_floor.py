"""How much of the noise family's world-model loss no model can remove: python docs/results/ttt_lift/noise_floor.py HELDOUT

The sensor-noise shift perturbs every camera frame, the world model's targets included. A model that predicted
each clean next frame exactly would still pay the noise itself: ``obs_weight x E[(noisy - clean)^2]``, with the
noise applied as the scene applies it (ObservationNoise: [0, 1] intensities, clipped, re-quantised to uint8).
This measures that floor on the clean frames of the unshifted held-out test episodes (HELDOUT: a run's
``ttt_ablations/heldout``, whose ``Lift-0-none-seed*`` stores the TTT runs left there), for each noise test
scene's std, and sets it beside the scene's loss before TTT in excess of the unshifted scenes' mean (both read
from the committed scene files). Writes
``noise_floor.json`` beside this file.
"""
import json
import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[3]))
from worldagen_rl.data.store import TrajectoryStore  # noqa: E402
from worldagen_rl.recipe import load_recipe  # noqa: E402
from worldagen_rl.acting.metrics import markdown_table  # noqa: E402
from worldagen_rl.transforms import ObservationNoise  # noqa: E402

HERE = Path(__file__).parent
RUNS = HERE / "test/ttt_ablations"
OBS_WEIGHT = load_recipe("recipes/lift/quickstart.yaml").loss.obs_weight  # what trained the policy (steps600-s0)
CAMERAS = [("observation", "image"), ("observation", "wrist_image")]


def results(folder: Path) -> list[dict]:
    return [json.loads(p.read_text())["result"] for p in sorted((RUNS / folder / "ttt/scenes").glob("*.json"))]


heldout = Path(sys.argv[1])
clean = [ep.select(*CAMERAS) for store in sorted(heldout.glob("Lift-0-none-seed*"))
         for ep in TrajectoryStore.open(store).episodes()]
unshifted = [r["before"]["world_model_loss"] for r in results(Path("unshifted"))]
reference = sum(unshifted) / len(unshifted)
rows = []
for scene in (r for r in results(Path("baseline")) if "noise" in r["shift"]):
    std, loss = scene["shift"]["noise"], scene["before"]["world_model_loss"]
    noise = ObservationNoise(std, in_keys=CAMERAS, seed=0)
    noisy = [noise(ep.clone()) for ep in clean]  # one draw per episode, both cameras
    squared = [((n[key].float() - ep[key].float()) / 255).pow(2).mean() for n, ep in zip(noisy, clean) for key in CAMERAS]
    floor = OBS_WEIGHT * float(torch.stack(squared).mean())
    excess = loss - reference
    rows.append({"scene": scene["scene"], "noise std": round(std, 4), "loss before": round(loss, 6),
                 "excess over unshifted": round(excess, 6), "noise floor": round(floor, 6),
                 "excess beyond the floor": round(excess - floor, 6)})
print(f"unshifted test scenes' mean held-out loss: {reference:.6f} ({len(unshifted)} scenes, {len(clean)} clean episodes)")
print(markdown_table(rows))
(HERE / "noise_floor.json").write_text(json.dumps({"unshifted_loss": reference, "episodes": len(clean),
                                                   "scenes": rows}, indent=1) + "\n")
