"""Every exported model (policies and LSTM detectors), run through ONNX Runtime, equals the trainer's network.

The Rust test train/tests/onnx_export.rs writes, for the smoke-trained policy
and for every committed onnx/policy_*.onnx, the inputs and the outputs the
trainer computes into target/onnx-check/*.json; this runs the same inputs
through onnxruntime and compares to the tolerance stated there (1e-5).
"""

import json
import pathlib

import numpy as np
import onnxruntime as ort
import pytest

ROOT = pathlib.Path(__file__).resolve().parents[2]
CHECKS = sorted((ROOT / "target" / "onnx-check").glob("*.json"))


def test_references_exist():
    assert CHECKS, "run `cargo test -p propguard-train --test onnx_export` first"


@pytest.mark.parametrize("ref", CHECKS, ids=lambda p: p.stem)
def test_onnx_runtime_matches_trainer(ref):
    r = json.loads(ref.read_text())
    sess = ort.InferenceSession(r["model"], providers=["CPUExecutionProvider"])
    if r.get("kind") == "detector":
        check_detector(sess, r)
        return
    obs = np.asarray(r["obs"], dtype=np.float32).reshape(r["rows"], r["width"])
    (out,) = sess.run(["action"], {"obs": obs})
    want = np.asarray(r["expected"], dtype=np.float32).reshape(r["rows"], r["outputs"])
    assert out.shape == want.shape
    assert np.max(np.abs(out - want)) <= r["tolerance"], np.max(np.abs(out - want))
    meta = sess.get_modelmeta().custom_metadata_map
    assert meta["kind"] == "policy"
    history = r["history_steps"]
    assert meta["observation_layout"] == ("v1h" if history else "v1")
    assert int(meta.get("history_steps", "0")) == history
    assert r["width"] == 18 + history * (3 + r["outputs"])
    assert int(meta["motors"]) == r["outputs"]


def check_detector(sess, r):
    """An LSTM detector: logits and softmax probabilities of [N, T, F] windows."""
    window = np.asarray(r["window"], dtype=np.float32).reshape(r["rows"], r["steps"], r["features"])
    logits, probs = sess.run(["logits", "probabilities"], {"window": window})
    want = np.asarray(r["expected_logits"], dtype=np.float32).reshape(r["rows"], r["classes"])
    assert logits.shape == want.shape
    assert np.max(np.abs(logits - want)) <= r["tolerance"], np.max(np.abs(logits - want))
    e = np.exp(want - want.max(axis=1, keepdims=True))
    assert np.max(np.abs(probs - e / e.sum(axis=1, keepdims=True))) <= r["tolerance"]
    meta = sess.get_modelmeta().custom_metadata_map
    assert meta["kind"] == "detector"
    assert int(meta["window_steps"]) == r["steps"]
