#!/usr/bin/env python3
"""Where do a policy's pick rollouts close the gripper? (docs/benchmark.md, "Why pick and push fail")

    python3 scripts/pick_diagnosis.py RUN/eval/step-N-episodes.jsonl [--joints 3] [--reach 0.9]

Reads the per-rollout records `covar eval` writes, takes the pick rollouts of the co-generation
model (not the refined ones), finds the first executed command that closes the gripper, and
reports how many close nearest the target block (chance: 1 in 3), which block they close nearest
against the one the instruction names (a confusion matrix: rows instructed red, green, blue;
uniform rows mean the colour word is not read), the median distance from the closing point to
the target, and that of closing at the centre of the blocks' scene range.
Joint actions are taken through the simulator's forward kinematics (data/sim.cpp); end-effector
actions (L = 3) are the point itself. Standard library only.
"""
import argparse
import json
import math
import statistics

COLOURS = {"red": 0, "green": 1, "blue": 2}
BLOCK_RANGE = ((0.34, 0.66), (0.30, 0.56))  # data/sim.cpp Sim::reset
BASE = (0.5, 0.0)


def end_effector(row, links):
    if len(row) == 3:  # (x, y, gripper)
        return row[0], row[1]
    x, y, angle = BASE[0], BASE[1], 0.0
    for q, length in zip(row[: len(links)], links):
        angle += q
        x += length * math.cos(angle)
        y += length * math.sin(angle)
    return x, y


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("episodes")
    ap.add_argument("--joints", type=int, default=3)
    ap.add_argument("--reach", type=float, default=0.9)
    a = ap.parse_args()
    n = a.joints
    links = [a.reach * (n - j) / (n * (n + 1) / 2) for j in range(n)]
    nearest = total = 0
    dist = []
    confusion = [[0, 0, 0] for _ in range(3)]
    with open(a.episodes) as f:
        for line in f:
            e = json.loads(line)
            if e["refined"] or e["group"] != "pick":
                continue
            s0 = e["init_state"]
            blocks = [(s0[n + 2 + 2 * i], s0[n + 3 + 2 * i]) for i in range(3)]
            target = next(v for k, v in COLOURS.items() if k in e["task"])
            c = e["controls"]
            width = len(c) // (e["frames"] + 1)
            rows = [c[i : i + width] for i in range(0, len(c), width)]
            close = next((k for k in range(1, len(rows)) if rows[k][-1] >= 0.5 > rows[k - 1][-1]), len(rows) - 1)
            p = end_effector(rows[close], links)
            d = [math.hypot(p[0] - b[0], p[1] - b[1]) for b in blocks]
            closest = min(range(3), key=lambda i: d[i])
            nearest += closest == target
            confusion[target][closest] += 1
            dist.append(d[target])
            total += 1
    if not total:
        raise SystemExit(f"{a.episodes}: no pick rollouts")
    centre = (sum(BLOCK_RANGE[0]) / 2, sum(BLOCK_RANGE[1]) / 2)
    grid = [(BLOCK_RANGE[0][0] + (BLOCK_RANGE[0][1] - BLOCK_RANGE[0][0]) * (i + 0.5) / 200,
             BLOCK_RANGE[1][0] + (BLOCK_RANGE[1][1] - BLOCK_RANGE[1][0]) * (j + 0.5) / 200)
            for i in range(200) for j in range(200)]
    centre_median = statistics.median(math.hypot(x - centre[0], y - centre[1]) for x, y in grid)
    print(f"pick rollouts: {total}")
    print(f"closing point nearest the target block: {nearest}/{total} (chance {total / 3:.0f})")
    print("instructed -> nearest at the close (red, green, blue):")
    for name, row in zip(COLOURS, confusion):
        print(f"  {name:5s} {row}")
    print(f"median distance closing point - target: {statistics.median(dist):.3f} "
          f"(grasp radius 0.035; closing at the centre of the scene range: {centre_median:.3f})")


if __name__ == "__main__":
    main()
