"""Closed-loop rollouts of a policy bundle in the embedded simulator, driven from Python.

    PYTHONPATH=build/python /usr/bin/python3 python/examples/rollout.py BUNDLE [SCENE ...]
        [--replan-every FRAMES] [--max-frames N] [--coarse]

Each plan is generated from the current observation and joint state, brought to the simulator's
control rate, and its first FRAMES control frames executed before the next plan, until the task
succeeds or N frames have run: what `covar eval` does with eval.replan_every (docs/python.md).
"""
import argparse

import covar

ap = argparse.ArgumentParser()
ap.add_argument("bundle")
ap.add_argument("scenes", nargs="*", type=int, default=[0, 1, 2])
ap.add_argument("--replan-every", type=int, default=8)
ap.add_argument("--max-frames", type=int, default=160)
ap.add_argument("--coarse", action="store_true", help="without the refinement model")
args = ap.parse_args()

policy = covar.Policy(args.bundle)
sim = covar.Sim(policy)
k = policy.action_stride  # control frames per plan row
print(f"{args.bundle}: step {policy.step} ({policy.stage}), {policy.weights} weights {policy.weights_hash}, "
      f"plans of {policy.action_steps} x {policy.action_dim}, {k} control frames per row")
successes = 0
for scene in args.scenes:
    info = sim.reset(scene)
    frames, plans = 0, 0
    while frames < args.max_frames and not sim.success():
        plan = policy.act(sim.render(), sim.joint_state(), info["instruction"], seed=plans,
                          control_stride=k, refined=not args.coarse)
        plans += 1
        for command in plan[1:1 + args.replan_every]:  # row 0 is the state the plan starts from
            sim.step(command)
            frames += 1
            if sim.success() or frames == args.max_frames:
                break
    successes += sim.success()
    print(f"scene {scene:2d}: {info['task']:<22} \"{info['instruction']}\": "
          f"{'success' if sim.success() else 'no success'} after {frames} frames, {plans} plans")
print(f"{successes}/{len(args.scenes)} successes")
