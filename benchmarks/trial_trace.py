"""Diagnostic: where a saved predictor takes the gripper in the first subgoal, chunk by chunk.

From ``seed``'s initial state, the predictor tracks the expert's real first keyframe; every executed chunk
prints the gripper's position, the object's, their distance and the gripper command, so a miss shows
where it happens (e.g. a grasp that closes a few centimetres short along the camera's depth axis).

    python -m benchmarks.trial_trace --task can --predictor /tmp/pred/predictor --seed 1050000
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch

from sweet_pipeline.evaluation.closed_loop import expert_reference, proprioception
from sweet_pipeline.predictor.modeling_goal_diffusion import GoalPolicy
from sweet_pipeline.sim.env import WRIST_CAMERA, make_env
from sweet_pipeline.sim.rollout import warm_up
from sweet_pipeline.tasks import get_task_spec


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--task", default="can", help="lift, can or square (default can)")
    p.add_argument("--predictor", required=True, help="a saved predictor directory (lerobot format)")
    p.add_argument("--seed", type=int, default=1050000, help="reset seed (default 1050000)")
    p.add_argument("--image-size", type=int, default=128, help="camera side (default 128, the pipeline's)")
    args = p.parse_args()
    torch.set_num_threads(2)
    spec = get_task_spec(args.task)
    sim = make_env(spec, args.image_size)
    policy = GoalPolicy.from_pretrained(Path(args.predictor))
    reference = expert_reference(sim, args.seed)
    obs = warm_up(sim, args.seed)
    frame, goal = sim.render(), reference.keyframes[1]
    generator = torch.Generator().manual_seed(args.seed)
    object_key = spec.object_obs[0]
    print(json.dumps({"expert_grasp_eef": reference.keyframe_eef[1].round(3).tolist()}))
    budget = spec.step_budgets(scripted=True)[0]
    for step in range(0, budget, policy.settings.n_action_steps):
        wrist = sim.render(policy.image_size, WRIST_CAMERA)[None] if policy.settings.wrist_camera else None
        chunk = policy.predict_chunk(frame[None], proprioception(obs, sim)[None], goal, generator, wrist=wrist)
        for action in chunk:
            obs = sim.step(action)
        frame = sim.render()
        eef, obj = np.asarray(obs["robot0_eef_pos"]), np.asarray(obs[object_key])
        print(json.dumps({"step": step + len(chunk), "eef": eef.round(3).tolist(), "object": obj.round(3).tolist(),
                          "eef_minus_object_cm": (100 * (eef - obj)).round(1).tolist(),
                          "gripper_command": round(float(chunk[-1][-1]), 2)}))


if __name__ == "__main__":
    main()
