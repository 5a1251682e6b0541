#!/usr/bin/env python3
"""Runs a policy exported by `smtgps export` in gymnasium's Pendulum-v1, noiselessly.

    python3 scripts/gym_eval.py POLICY.safetensors [--json]

For each task of the file's `task_order` (a condition [theta0 rad, theta_dot0 rad/s] of
`conditions`) it resets `gymnasium.make("Pendulum-v1").unwrapped`, sets `env.state` to the
condition, and rolls the policy's mean action out as smtgps evaluates it: T = `horizon` states
x_0 .. x_{T-1}, an action at each, T - 1 environment steps. It prints the final |wrap(theta)| at
x_{T-1} and gymnasium's cost sum over the T states and actions of
wrap(theta)^2 + 0.1 theta_dot^2 + 0.001 u^2 (u clipped to +-max_torque): the T - 1 steps'
negated rewards plus the same term at the last state. These are the `final_goal_error` and
`benchmark_cost` of smtgps's `global` rows in results.csv.

The file is read with numpy alone (no safetensors package): an 8-byte little-endian header
length, a JSON header, then the F64 tensors at their data_offsets. The network reads the float64
state `env.state`, not gymnasium's observation, which is float32: its features
[cos theta, sin theta, theta_dot] are computed here in float64, as smtgps does (float32 rounds
each input by up to ~6e-8 relative: on a policy that swings about, enough to move the final angle
by 1e-2 rad). The physics are set from the file's `environment_params` (Pendulum-v1's defaults
unless the run changed them; a note on stderr says so).

Needs numpy and gymnasium: `pip install gymnasium numpy`.
"""

import argparse
import json
import math
import struct
import sys

try:
    import numpy as np
except ImportError:
    sys.exit("gym_eval.py needs numpy: pip install gymnasium numpy")

FORMAT = "smtgps-policy"
FORMAT_VERSION = "1"
# Pendulum-v1's own physics (gymnasium's PendulumEnv defaults), as smtgps's [env] keys.
PENDULUM_V1 = {
    "gravity": 10.0,
    "mass": 1.0,
    "length": 1.0,
    "dt": 0.05,
    "max_torque": 2.0,
    "max_speed": 8.0,
}


def load_policy(path):
    """The tensors (name -> float64 array) and the metadata (str -> str) of a policy file."""
    with open(path, "rb") as f:
        data = f.read()
    if len(data) < 8:
        raise ValueError(f"{path}: {len(data)} bytes, not a safetensors file")
    (n,) = struct.unpack("<Q", data[:8])
    if 8 + n > len(data):
        raise ValueError(f"{path}: header of {n} bytes runs past the end ({len(data)} bytes)")
    header = json.loads(data[8 : 8 + n].decode("utf-8"))
    metadata = header.pop("__metadata__", None) or {}
    if metadata.get("format") != FORMAT:
        raise ValueError(
            f"{path}: format {metadata.get('format')!r}, expected {FORMAT!r} "
            "(a file written by `smtgps export`)"
        )
    if metadata.get("format_version") != FORMAT_VERSION:
        raise ValueError(
            f"{path}: format_version {metadata.get('format_version')!r}, this script reads "
            f"{FORMAT_VERSION!r}"
        )
    base = 8 + n
    tensors = {}
    for name, info in header.items():
        if info["dtype"] != "F64":
            raise ValueError(f"{path}: tensor {name} is {info['dtype']}, expected F64")
        start, end = info["data_offsets"]
        shape = tuple(info["shape"])
        count = int(np.prod(shape, dtype=np.int64))
        if end - start != 8 * count or base + end > len(data):
            raise ValueError(f"{path}: tensor {name}: data_offsets {start}..{end} do not fit")
        tensors[name] = np.frombuffer(data, dtype="<f8", count=count, offset=base + start).reshape(
            shape
        )
    return tensors, metadata


class Policy:
    """The mean action u = MLP(phi(x) * scale + bias) of an exported policy (before clipping)."""

    def __init__(self, tensors, metadata):
        arch = json.loads(metadata["architecture"])
        self.sizes = arch["sizes"]
        self.activation = arch["activation"]
        self.features = arch["features"]
        self.d_state = arch["d_state"]
        n_layers = len(self.sizes) - 1
        self.weights = [tensors[f"layers.{l}.weight"] for l in range(n_layers)]
        self.biases = [tensors[f"layers.{l}.bias"] for l in range(n_layers)]
        self.scale = tensors["input.scale"]
        self.bias = tensors["input.bias"]
        self.variance = tensors["policy.variance"]
        self.limit = tensors["action.limit"]
        for l, (w, b) in enumerate(zip(self.weights, self.biases)):
            if w.shape != (self.sizes[l + 1], self.sizes[l]) or b.shape != (self.sizes[l + 1],):
                raise ValueError(
                    f"layer {l}: shapes {w.shape}, {b.shape} do not match {self.sizes}"
                )
        if self.activation not in ("relu", "leaky-relu", "softplus", "tanh"):
            raise ValueError(f"unknown activation {self.activation!r}")
        if self.features not in ("state", "angle-trig"):
            raise ValueError(f"unknown features {self.features!r}")

    def phi(self, x):
        x = np.asarray(x, dtype=np.float64)
        if self.features == "state":
            return x
        return np.concatenate(([np.cos(x[0]), np.sin(x[0])], x[1:]))

    def sigma(self, z):
        if self.activation == "relu":
            return np.maximum(z, 0.0)
        if self.activation == "leaky-relu":
            return np.where(z > 0.0, z, 0.01 * z)
        if self.activation == "softplus":
            return np.where(z > 36.0, z, np.log1p(np.exp(np.minimum(z, 36.0))))
        return np.tanh(z)

    def mean_action(self, x):
        a = self.phi(x) * self.scale + self.bias
        last = len(self.weights) - 1
        for l, (w, b) in enumerate(zip(self.weights, self.biases)):
            z = w @ a + b
            a = self.sigma(z) if l < last else z
        return a


def evaluate(path):
    """Per task of the file's task_order: its noiseless Pendulum-v1 rollout's outcome."""
    tensors, metadata = load_policy(path)
    environment = metadata.get("environment")
    if environment != "pendulum":
        raise SystemExit(
            f"{path}: environment {environment!r}: gym_eval.py runs pendulum policies only "
            "(gymnasium's Pendulum-v1); other environments have no gymnasium counterpart here"
        )
    try:
        import gymnasium
        from gymnasium.envs.classic_control.pendulum import angle_normalize
    except ImportError:
        msg = "gym_eval.py needs gymnasium (and numpy): pip install gymnasium numpy"
        raise SystemExit(msg) from None
    policy = Policy(tensors, metadata)
    horizon = int(metadata["horizon"])
    conditions = json.loads(metadata["conditions"])
    task_order = json.loads(metadata["task_order"])
    trained = int(metadata["task"])
    params = dict(PENDULUM_V1)
    params.update(json.loads(metadata.get("environment_params", "{}")))
    params["dt"] = float(metadata["dt"])
    if float(policy.limit[0]) != params["max_torque"]:
        raise ValueError(
            f"action.limit {policy.limit} differs from max_torque {params['max_torque']}"
        )
    differs = {k: v for k, v in params.items() if v != PENDULUM_V1[k]}
    if differs:
        print(
            f"note: the policy's pendulum differs from Pendulum-v1's defaults in {differs}; "
            "the environment is set to it",
            file=sys.stderr,
        )

    env = gymnasium.make("Pendulum-v1").unwrapped
    env.g, env.m, env.l = params["gravity"], params["mass"], params["length"]
    env.dt, env.max_torque, env.max_speed = params["dt"], params["max_torque"], params["max_speed"]
    rows = []
    for k, c in enumerate(task_order):
        theta0, theta_dot0 = conditions[c]
        env.reset(seed=0)
        env.state = np.array([theta0, theta_dot0], dtype=np.float64)
        cost = 0.0
        for _ in range(horizon - 1):
            u = policy.mean_action(env.state)
            _, reward, _, _, _ = env.step(np.asarray(u, dtype=np.float64))
            cost -= float(reward)
        # The last state's action is taken but not stepped (smtgps's T states, T - 1 steps).
        theta, theta_dot = env.state
        u = float(np.clip(policy.mean_action(env.state)[0], -env.max_torque, env.max_torque))
        cost += float(angle_normalize(theta) ** 2 + 0.1 * theta_dot**2 + 0.001 * u**2)
        rows.append(
            {
                "task": k + 1,
                "condition": c,
                "start": [theta0, theta_dot0],
                "trained": k < trained,
                "final_abs_theta": abs(float(angle_normalize(theta))),
                "cost": cost,
            }
        )
    env.close()
    return metadata, rows


def main():
    parser = argparse.ArgumentParser(
        description="Run a policy exported by `smtgps export` in gymnasium's Pendulum-v1 "
        "(noiseless, from each task's condition): final |theta| and gymnasium's cost per task."
    )
    parser.add_argument("policy", help="the .safetensors file `smtgps export` wrote")
    parser.add_argument("--json", action="store_true", help="print the results as JSON")
    args = parser.parse_args()
    try:
        metadata, rows = evaluate(args.policy)
    except (OSError, ValueError, KeyError) as e:
        sys.exit(f"gym_eval.py: {e}")
    if args.json:
        print(
            json.dumps(
                {
                    "policy": args.policy,
                    "environment": metadata["environment"],
                    "after_task": int(metadata["task"]),
                    "horizon": int(metadata["horizon"]),
                    "tasks": rows,
                },
                indent=2,
            )
        )
        return
    print(
        f"{args.policy}: the policy after task {metadata['task']} in gymnasium Pendulum-v1 "
        f"(noiseless, T = {metadata['horizon']} states)"
    )
    print(
        f"{'task':>4} {'condition':>9} {'theta0/pi':>9} {'trained':>7} "
        f"{'final |theta| (rad)':>19} {'cost':>14}"
    )
    for r in rows:
        print(
            f"{r['task']:>4} {r['condition']:>9} {r['start'][0] / math.pi:>9.4f} "
            f"{'yes' if r['trained'] else 'no':>7} {r['final_abs_theta']:>19.9f} {r['cost']:>14.6f}"
        )


if __name__ == "__main__":
    main()
