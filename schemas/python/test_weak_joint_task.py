"""The Python weak-joint subtask's linear map (Table I, joint torque row) against the
formula written out independently here."""

import contextlib
import io
import json
import os
import unittest

import strata_schemas as ss
import weak_joint_task as wj

HERE = os.path.dirname(os.path.abspath(__file__))


class WeakJointTaskTest(unittest.TestCase):
    def state(self):
        with open(os.path.join(HERE, "..", "golden", "state.json")) as f:
            state = ss.from_json(ss.State, json.load(f))
        state.q = [0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7]
        state.q_v = [0.1, 0.2, 0.3, 0.4, 0.5, 0.61, 0.7]
        state.qdot = [0.0, 0.0, 0.0, 0.0, 0.0, -0.2, 0.0]
        state.seq = 99
        return state

    def test_row_and_lambda_follow_eq8_for_joint_6(self):
        k = [400.0] * 7
        c = wj.contribution(self.state(), "w", 2, 5, k, 1.5, 0.0)
        self.assertEqual((c.a.rows, c.a.cols), (1, 7))
        self.assertEqual(c.a.data, [0, 0, 0, 0, 0, 400.0, 0])
        sigma = 400.0 * 0.01  # K (q_v − q) on joint 6
        # λ = Λ(σ_d − σ) − η with η = −K q̇
        self.assertAlmostEqual(c.lambda_[0], 1.5 * (0.0 - sigma) + 400.0 * -0.2, places=9)
        self.assertAlmostEqual(c.error_norm, sigma, places=9)
        self.assertEqual((c.task_id, c.priority, c.state_seq), ("w", 2, 99))
        ss.encode(c)  # a valid message

    def test_model_replies_that_do_not_decode_are_skipped(self):
        with open(os.path.join(HERE, "..", "golden", "model.bin"), "rb") as f:
            good = f.read()
        wrong_kind = ss.encode(ss.Command(seq=1, q_v=[], qdot_v=[], combiner_id="main"))
        skipped = {}
        stderr = io.StringIO()
        with contextlib.redirect_stderr(stderr):
            self.assertIsNone(wj.first_model([b"not a Model", wrong_kind, b"not a Model"], skipped))
            model = wj.first_model([b"not a Model", good, wrong_kind], skipped)
        self.assertEqual(model, ss.decode(ss.Model, good))
        self.assertEqual(sum(skipped.values()), 4)
        self.assertEqual(len(skipped), 2)
        lines = stderr.getvalue().splitlines()
        self.assertEqual(len(lines), 2, lines)  # each reason once
        self.assertIn("skipped a Model reply that does not decode: schema version 28526", lines[0])
        self.assertIn("payload is a Command (2), expected Model", lines[1])

    def test_arguments_are_checked(self):
        for bad in (["--priority", "0"], ["--gain", "-1"], ["--id", "a/b"], ["--id", ""], ["--id", "a\tb"], ["--id", "a@b"]):
            with self.assertRaises(SystemExit):
                wj.parse_args(bad)
        self.assertEqual(wj.parse_args(["--id", "Türgriff-λ_2.x"]).id, "Türgriff-λ_2.x")
        self.assertFalse(wj.parse_args([]).lockstep)
        self.assertTrue(wj.parse_args(["--lockstep"]).lockstep)


if __name__ == "__main__":
    unittest.main()
