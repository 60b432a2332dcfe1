"""Closed-loop rollouts of a policy bundle in the embedded simulator, driven from Python.

    PYTHONPATH=build/python /usr/bin/python3 python/examples/rollout.py BUNDLE [SCENES] [REPLAN_ROWS]

Each plan is generated from the current observation and joint state, brought to the simulator's
control rate, and its first REPLAN_ROWS rows' worth of control frames executed before replanning
(docs/python.md).
"""
import sys

import covar

bundle = sys.argv[1]
scenes = int(sys.argv[2]) if len(sys.argv) > 2 else 5
replan_rows = int(sys.argv[3]) if len(sys.argv) > 3 else 2

policy = covar.Policy(bundle)
sim = covar.Sim(policy)
k = policy.action_stride  # control frames per plan row
print(f"{bundle}: step {policy.step} ({policy.stage}), {policy.weights} weights {policy.weights_hash}, "
      f"plans of {policy.action_steps} x {policy.action_dim}, {k} control frames per row")
successes = 0
for scene in range(scenes):
    info = sim.reset(scene)
    frames, plans = 0, 0
    while frames < 60 and not sim.success():
        plan = policy.act(sim.render(), sim.joint_state(), info["instruction"], seed=plans, control_stride=k)
        plans += 1
        for command in plan[1:1 + replan_rows * k]:  # row 0 is the state the plan starts from
            sim.step(command)
            frames += 1
            if sim.success():
                break
    successes += sim.success()
    print(f"scene {scene}: {info['task']:<18} \"{info['instruction']}\": "
          f"{'success' if sim.success() else 'no success'} after {frames} frames, {plans} plans")
print(f"{successes}/{scenes} successes")
