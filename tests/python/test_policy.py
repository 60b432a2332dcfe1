"""The covar Python module (issue 19, docs/python.md), run by /usr/bin/python3 from ctest.

Trains the tiny run, exports its bundle, and checks that Policy.act gives `covar sample`'s actions
bitwise on the same bundle, frame, state, instruction and seed (at the model's rate, refined or
not, and at the control rate); that errors are covar.Error with the CLI's message; that the GIL is
released during generation and concurrent calls give the sequential results; and that Sim drives
a rollout. Every child process is waited for by subprocess (by its PID).
"""
import os
import shutil
import subprocess
import sys
import tempfile
import threading
import unittest

import numpy as np

import covar

COVAR = os.environ["COVAR"]
TINY = os.path.join(os.environ["COVAR_SOURCE_DIR"], "configs", "tiny.toml")


def run(*args):
    """Runs the covar binary; returns (exit code, combined output)."""
    p = subprocess.run([COVAR, *args], stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, timeout=240)
    return p.returncode, p.stdout


def control_csv(path):
    """actions_control.csv rows (time column dropped), as float64."""
    with open(path) as f:
        lines = f.read().splitlines()[1:]
    return np.array([[float(v) for v in line.split(",")[1:]] for line in lines])


class PolicyTest(unittest.TestCase):
    @classmethod
    def setUpClass(cls):
        cls.dir = tempfile.mkdtemp(prefix="covar-python-")
        cls.run_dir = os.path.join(cls.dir, "run")
        cls.bundle = os.path.join(cls.dir, "bundle")
        code, out = run("train", TINY, "--workers", "0", "--run-dir", cls.run_dir)
        assert code == 0, out
        code, out = run("export", cls.run_dir, "--out", cls.bundle)
        assert code == 0, out
        # The reference: covar sample from scene 3 (its frame, state and instruction), seed 5.
        cls.ref = os.path.join(cls.dir, "ref")
        code, out = run("sample", cls.bundle, "--scene", "3", "--seed", "5", "--control-rate", "10",
                        "--out", cls.ref)
        assert code == 0, out
        # The bundle needs no dataset.
        shutil.move(os.path.join(cls.run_dir, "data"), os.path.join(cls.dir, "data.moved"))
        cls.policy = covar.Policy(cls.bundle)

    @classmethod
    def tearDownClass(cls):
        shutil.rmtree(cls.dir)

    def scene3(self):
        sim = covar.Sim(self.policy)
        info = sim.reset(3)
        return sim, info, sim.render(), sim.joint_state()

    def test_actions_equal_covar_sample_bitwise(self):
        p = self.policy
        self.assertTrue(p.is_bundle)
        self.assertTrue(p.has_refine)
        self.assertEqual((p.step, p.stage, p.weights), (10, "refine", "ema"))
        sim, info, image, state = self.scene3()
        self.assertEqual(info["instruction"], open(os.path.join(self.ref, "clip.txt")).read().strip())
        self.assertEqual(image.dtype, np.uint8)
        self.assertEqual(image.shape, (32, 32, 3))  # the training data's resolution; the model's is 16
        ref_state = np.array([float(v) for v in open(os.path.join(self.ref, "state.csv")).read().split(",")],
                             dtype=np.float32)
        np.testing.assert_array_equal(state, ref_state)
        coarse = p.act(image, state, info["instruction"], seed=5, refined=False)
        refined = p.act(image, state, info["instruction"], seed=5)
        self.assertEqual(coarse.dtype, np.float32)
        self.assertEqual(coarse.shape, (p.action_steps, p.action_dim))
        self.assertEqual(coarse.tobytes(), np.load(os.path.join(self.ref, "actions.npy")).tobytes())
        self.assertEqual(refined.tobytes(), np.load(os.path.join(self.ref, "actions_refined.npy")).tobytes())
        self.assertNotEqual(refined.tobytes(), coarse.tobytes())
        # Another seed, other actions (so the equality above could fail).
        other = p.act(image, state, info["instruction"], seed=6)
        self.assertNotEqual(other.tobytes(), refined.tobytes())
        # At the simulator's control rate: covar sample's executed commands (row 0 there is the
        # measured state, here the spline's value at the plan's row 0).
        k = p.action_stride
        controls = p.act(image, state, info["instruction"], seed=5, control_stride=k)
        self.assertEqual(controls.shape, ((p.action_steps - 1) * k + 1, p.action_dim))
        ref = control_csv(os.path.join(self.ref, "actions_control.csv"))
        self.assertEqual(ref.shape, controls.shape)
        np.testing.assert_array_equal(controls[1:], ref[1:])
        # Another stride: the same plan through the same spline, twice the rows.
        fine = p.act(image, state, info["instruction"], seed=5, control_stride=2 * k)
        self.assertEqual(fine.shape, ((p.action_steps - 1) * 2 * k + 1, p.action_dim))
        # Frames: (F, H, W, 3) uint8, and the actions are the same with them.
        acts, frames = p.act(image, state, info["instruction"], seed=5, return_frames=True)
        self.assertEqual(frames.shape, (p.frames, *p.image_size, 3))
        self.assertEqual(frames.dtype, np.uint8)
        self.assertEqual(acts.tobytes(), refined.tobytes())
        # Any image size is brought to the model's as training clips were.
        big = np.repeat(np.repeat(image, 2, axis=0), 2, axis=1)
        self.assertEqual(p.act(big, state, info["instruction"], seed=5).shape, refined.shape)

    def test_errors_are_covar_error_with_the_cli_message(self):
        missing = os.path.join(self.dir, "no-such-bundle")
        with self.assertRaises(covar.Error) as e:
            covar.Policy(missing)
        code, out = run("sample", missing, "--scene", "0", "--out", os.path.join(self.dir, "x"))
        self.assertNotEqual(code, 0)
        self.assertEqual(out.strip().splitlines()[-1], "covar: " + str(e.exception))
        self.assertIsInstance(e.exception, RuntimeError)
        _, _, image, state = self.scene3()
        with self.assertRaisesRegex(covar.Error, r"^joint state of 2 values: the policy's actions have 4 dims"):
            self.policy.act(image, [0.0, 1.0], "open the drawer")
        with self.assertRaisesRegex(covar.Error, r"^image: expected a uint8 RGB array \(height, width, 3\), got "
                                                 r"float64 \(32, 32, 3\)"):
            self.policy.act(image.astype(np.float64), state, "open the drawer")
        with self.assertRaisesRegex(covar.Error, r"^image: expected a uint8 RGB array"):
            self.policy.act(image[:, :, 0], state, "open the drawer")
        with self.assertRaisesRegex(covar.Error, r"^scene 30: .* has 30 evaluation scenes \(0\.\.29\)"):
            covar.Sim(self.policy).reset(30)
        with self.assertRaisesRegex(covar.Error, r"call reset\(scene\) first"):
            covar.Sim(self.policy).render()
        with self.assertRaisesRegex(covar.Error, r"^control_stride: -1"):
            self.policy.act(image, state, "open the drawer", control_stride=-1)

    def test_gil_released_and_threads_take_turns(self):
        _, info, image, state = self.scene3()
        want = self.policy.act(image, state, info["instruction"], seed=5).tobytes()
        # With a switch interval longer than the test, the worker below keeps the GIL from one
        # act() to the next: this thread runs (and stops it) only if act() releases the GIL. It
        # calls act() until told to stop, at most `cap` times; without the release it reaches the
        # cap. No timing: under any load this thread gets in during one of the calls.
        cap, stop, calls, started = 200, [False], [0], threading.Event()

        def worker():
            started.set()
            while not stop[0] and calls[0] < cap:
                got = self.policy.act(image, state, info["instruction"], seed=5).tobytes()
                if calls[0] < 3:
                    results.append(got)
                calls[0] += 1

        results = []
        old = sys.getswitchinterval()
        sys.setswitchinterval(100.0)
        try:
            t = threading.Thread(target=worker)
            t.start()
            started.wait()
            stop[0] = True
            t.join()
        finally:
            sys.setswitchinterval(old)
        self.assertLess(calls[0], cap)
        while len(results) < 3:  # the worker may have been stopped before its third call
            results.append(self.policy.act(image, state, info["instruction"], seed=5).tobytes())
        # Two threads at once: each call gives what a lone call gives.
        threads = [threading.Thread(target=lambda: results.append(
            self.policy.act(image, state, info["instruction"], seed=5).tobytes())) for _ in range(2)]
        for th in threads:
            th.start()
        for th in threads:
            th.join()
        self.assertEqual(results, [want] * 5)

    def test_sim_rollout_loop(self):
        # Open loop as covar eval runs it: plan from the scene, execute the control rows, hold the
        # last one. The arm moves to the last command (as far as its joint limits allow) and the
        # gripper takes it.
        p = self.policy
        sim, info, image, state = self.scene3()
        plan = p.act(image, state, info["instruction"], seed=5, control_stride=p.action_stride)
        before = sim.state()
        for row in list(plan[1:]) + [plan[-1]] * p.hold_frames:
            sim.step(row)
        self.assertNotEqual(sim.state(), before)
        after = sim.joint_state().astype(np.float64)
        start = state.astype(np.float64)
        self.assertTrue(np.all(np.abs(after[:-1] - plan[-1][:-1]) <= np.abs(start[:-1] - plan[-1][:-1]) + 1e-6),
                        (start, after, plan[-1]))
        self.assertLess(np.abs(after[:-1] - plan[-1][:-1]).min(), 1e-4)  # a joint within its limits
        self.assertEqual(after[-1], plan[-1][-1])
        # The same commands from the same scene give the same state (the simulator is deterministic).
        again = covar.Sim(p)
        again.reset(3)
        for row in list(plan[1:]) + [plan[-1]] * p.hold_frames:
            again.step(row)
        self.assertEqual(again.state(), sim.state())
        self.assertIsInstance(sim.success(), bool)
        with self.assertRaisesRegex(covar.Error, r"^step: a command of 2 values, the simulator takes 4"):
            sim.step([0.0, 0.0])
        # Scene k is covar sample --scene k's: a held-out scene has a held-out phrasing.
        held = covar.Sim(p).reset(p.scene_count - 1)
        self.assertEqual(held["phrasing"], "held_out")

    def test_docs_example_runs(self):
        # docs/python.md's example, as shipped: one line per scene and a total.
        example = os.path.join(os.environ["COVAR_SOURCE_DIR"], "python", "examples", "rollout.py")
        p = subprocess.run([sys.executable, example, self.bundle, "0", "16", "29", "--max-frames", "24"],
                           stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, timeout=240)
        self.assertEqual(p.returncode, 0, p.stdout)
        lines = [l for l in p.stdout.splitlines() if not l.startswith("[")]  # log lines start with a time
        self.assertRegex(lines[0], r"step 10 \(refine\), ema weights [0-9a-f]{16}, plans of 8 x 4, 6 control")
        self.assertRegex(lines[1], r'^scene  0: open_drawer +"open the drawer": (success|no success) after')
        self.assertRegex(lines[2], r'^scene 16: close_drawer +"')
        self.assertRegex(lines[3], r'^scene 29: push_blue_block_right +".*": (success|no success) after '
                                   r'([0-9]|1[0-9]|2[0-4]) frames, [1-4] plans$')
        self.assertRegex(lines[-1], r"^[0-3]/3 successes$")


if __name__ == "__main__":
    unittest.main(verbosity=2)
