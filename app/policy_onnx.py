"""A policy file (``tpq_policy``) as an ONNX model, where its features are linear in the
observation (``tpq policy onnx FILE --out MODEL``; the ``onnx`` extra).

Features of degree at most one (Gymnasium's ``[1, obs / obs_scale]``, Cart-Pole's, Acrobot's)
fold into one affine map: the logits are ``obs @ W + b`` with W_ia = Σ_f θ_af / scale_j(f) over
the features f = z_j(f) of observation entry i, and b_a = Σ_f θ_af c_f, c_f the constant part
(1 for the bias, −offset_j / scale_j for z_j). The model: input ``obs`` (n, O) float64, outputs
``probs`` (n, A) (Softmax of the logits) and ``logits``. Folding reorders the sums: its
probabilities equal the loader's to about 1e-15, not bit for bit. A feature of degree two or
more (Mountain Car, the Bicycle) has no such map and is refused by name.

A Gaussian policy on a Box (``actions.kind`` ``"box"``) exports its mean action instead: output
``action`` (n, U), the affine map's θ φ(obs) clipped to the Box (what the loader's ``greedy``
returns), and ``mean`` unclipped; the fixed σ is in the model's metadata (``sd``), for a caller
that samples.
"""

from __future__ import annotations

from typing import Any

import numpy as np

__all__ = ["affine_policy", "onnx_model"]


def affine_policy(data: dict[str, Any]) -> tuple[np.ndarray, np.ndarray]:
    """``(W (O, A), b (A,))`` of a policy file whose features are linear in the observation,
    else ``ValueError`` naming the first feature that is not."""
    import tpq_policy

    policy = tpq_policy.from_dict(data)
    spec = data["features"]
    if spec.get("kind") != "polynomial":
        raise ValueError(f"features of kind {spec.get('kind')!r} are not written out: no "
                         "ONNX model (only a linear polynomial feature map has one)")
    variables, terms = spec["variables"], np.asarray(spec["terms"], dtype=np.int64)
    names = spec.get("names") or [str(f) for f in range(len(terms))]
    n_obs = max(v["index"] for v in variables) + 1
    theta = policy.theta  # (A, F)
    W = np.zeros((n_obs, policy.n_actions))
    b = np.zeros(policy.n_actions)
    for f, exps in enumerate(terms):
        if exps.sum() == 0:
            b += theta[:, f]
            continue
        j = int(np.flatnonzero(exps)[0])
        v = variables[j]
        if exps.sum() > 1 or v.get("transform") is not None:
            raise ValueError(f"feature {names[f]!r} is not linear in the observation (degree "
                             f"{int(exps.sum())}{', transformed' if v.get('transform') else ''})"
                             ": no ONNX model for this policy")
        W[v["index"]] += theta[:, f] / v["scale"]
        b -= theta[:, f] * v["offset"] / v["scale"]
    return W, b


def onnx_model(data: dict[str, Any]) -> bytes:
    """The serialised ONNX model of the policy file ``data`` (:func:`affine_policy`)."""
    import onnx
    from onnx import TensorProto, helper, numpy_helper

    W, b = affine_policy(data)
    n_obs, n_act = W.shape
    if data["actions"].get("kind") == "box":
        return _box_model(data, W, b)
    graph = helper.make_graph(
        [helper.make_node("MatMul", ["obs", "W"], ["z"]),
         helper.make_node("Add", ["z", "b"], ["logits"]),
         helper.make_node("Softmax", ["logits"], ["probs"], axis=-1)],
        "tpq_policy",
        [helper.make_tensor_value_info("obs", TensorProto.DOUBLE, ["n", n_obs])],
        [helper.make_tensor_value_info("probs", TensorProto.DOUBLE, ["n", n_act]),
         helper.make_tensor_value_info("logits", TensorProto.DOUBLE, ["n", n_act])],
        [numpy_helper.from_array(W, "W"), numpy_helper.from_array(b, "b")])
    model = helper.make_model(graph, producer_name="tpq",
                              opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8  # what onnxruntime releases of the last years all read
    meta = model.metadata_props.add()
    meta.key, meta.value = "actions", ",".join(data["actions"]["names"])
    onnx.checker.check_model(model)
    return bytes(model.SerializeToString())


def _box_model(data: dict[str, Any], W: np.ndarray, b: np.ndarray) -> bytes:
    """A Gaussian Box policy's model: ``mean`` = obs @ W + b and ``action`` = it clipped to
    [low, high] (elementwise Max and Min: ONNX's Clip takes scalar bounds only)."""
    import onnx
    from onnx import TensorProto, helper, numpy_helper

    n_obs, n_act = W.shape
    acts = data["actions"]
    low, high = np.asarray(acts["low"], np.float64), np.asarray(acts["high"], np.float64)
    graph = helper.make_graph(
        [helper.make_node("MatMul", ["obs", "W"], ["z"]),
         helper.make_node("Add", ["z", "b"], ["mean"]),
         helper.make_node("Max", ["mean", "low"], ["above"]),
         helper.make_node("Min", ["above", "high"], ["action"])],
        "tpq_policy",
        [helper.make_tensor_value_info("obs", TensorProto.DOUBLE, ["n", n_obs])],
        [helper.make_tensor_value_info("action", TensorProto.DOUBLE, ["n", n_act]),
         helper.make_tensor_value_info("mean", TensorProto.DOUBLE, ["n", n_act])],
        [numpy_helper.from_array(W, "W"), numpy_helper.from_array(b, "b"),
         numpy_helper.from_array(low, "low"), numpy_helper.from_array(high, "high")])
    model = helper.make_model(graph, producer_name="tpq",
                              opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8
    for key, value in (("actions", ",".join(acts["names"])),
                       ("sd", ",".join(repr(float(x)) for x in acts["sd"]))):
        meta = model.metadata_props.add()
        meta.key, meta.value = key, value
    onnx.checker.check_model(model)
    return bytes(model.SerializeToString())
