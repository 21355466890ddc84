"""ONNX export: `python -m train.export DIR --onnx F.onnx` gives the Flax policy's actions and
carry step for step under onnxruntime, `train.replay` runs the file as it runs the export, and bad
input is a one-line error."""

import json
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from train import export as export_lib
from train import networks as networks_lib

onnxruntime = pytest.importorskip("onnxruntime")
pytest.importorskip("jax2onnx")
pytest.importorskip("onnx")

ROBOT = "kangaroo"


def _export(directory, obs_size, action_scale, lstm_sizes=(8, 6), policy="lstm",
            output_gain=2.0, seed=0, robot=ROBOT):
  """A tiny actor with non-trivial params and observation statistics, exported to `directory`.

  `output_gain` scales every parameter, so the actions are a sizeable share of the limits.
  """
  cfg = networks_lib.NetworkConfig(policy=policy, lstm_sizes=lstm_sizes, policy_hidden_sizes=(8,))
  nu = len(action_scale)
  nets = networks_lib.make_networks(cfg, {"state": (obs_size,), "privileged_state": (3,)}, nu,
                                    action_scale)
  params = networks_lib.init_params(nets, jax.random.PRNGKey(seed))["policy"]
  params = jax.tree.map(lambda x: output_gain * x, params)
  obs = 2.0 + 3.0 * jax.random.normal(jax.random.PRNGKey(seed + 1), (16, obs_size))
  stats = networks_lib.update_statistics(networks_lib.init_statistics(obs_size), obs)
  export_lib.export_policy(str(directory), nets, params, stats,
                           extra_config={"robot": robot, "method": "bor", "residual": True})
  return str(directory)


def _to_onnx(directory, out):
  """The CLI's conversion, in-process; the path of the file it wrote.

  jax2onnx's first conversion in a process loads all its plugins (about 20 s on 2 CPU cores), so
  the tests that convert are marked slow.
  """
  assert export_lib.main([str(directory), "--onnx", str(out)]) == 0
  return str(out)


@pytest.fixture(scope="module")
def lstm_export(tmp_path_factory):
  """(export dir, its .onnx): a 2-layer LSTM of unequal widths (8, 6), 5 obs, 4 torques."""
  root = tmp_path_factory.mktemp("onnx")
  d = _export(root / "run" / "export", 5, [10.0, 20.0, 30.0, 40.0])
  return d, _to_onnx(root / "run", root / "policy.onnx")  # the run folder resolves to export/


def _observations(steps, batch, n, seed=0):
  rng = np.random.default_rng(seed)
  return (2.0 + 3.0 * rng.normal(size=(steps, batch, n))).astype(np.float32)


@pytest.mark.slow
def test_onnx_step_matches_flax_over_a_200_step_rollout(lstm_export):
  d, path = lstm_export
  flax = export_lib.load_exported(d)
  scale = np.asarray(flax.config["action_scale"], np.float32)
  runtime = onnxruntime.InferenceSession(path, providers=["CPUExecutionProvider"])
  assert [i.name for i in runtime.get_inputs()] == ["obs", "h_in", "c_in"]
  assert [o.name for o in runtime.get_outputs()] == ["action", "h_out", "c_out"]
  batch, layers, width = 3, 2, 8
  carry = flax.init_carry((batch,))
  h = np.zeros((layers, batch, width), np.float32)
  c = np.zeros_like(h)
  for obs in _observations(200, batch, 5):
    carry, mean = flax.policy_fn(carry, jnp.asarray(obs))
    action, h, c = runtime.run(None, {"obs": obs, "h_in": h, "c_in": c})
    assert action.shape == (batch, 4)
    # In units of the torque limits (the network's output).
    np.testing.assert_allclose(action / scale, np.asarray(mean) / scale, rtol=0, atol=1e-5)
    for i, (ci, hi) in enumerate(carry):  # flax's (c, h) per layer, padded to the widest
      size = ci.shape[-1]
      np.testing.assert_allclose(h[i, :, :size], np.asarray(hi), rtol=1e-5, atol=1e-5)
      np.testing.assert_allclose(c[i, :, :size], np.asarray(ci), rtol=1e-5, atol=1e-5)
      assert not h[i, :, size:].any() and not c[i, :, size:].any()
  assert np.abs(action / scale).max() > 0.05  # the actions are no near-zero check


@pytest.mark.slow
def test_onnx_metadata_holds_the_export_config(lstm_export):
  d, path = lstm_export
  import onnx  # pylint: disable=g-import-not-at-top
  model = onnx.load(path)
  meta = {p.key: p.value for p in model.metadata_props}
  with open(os.path.join(d, "config.json")) as f:
    config = json.load(f)
  assert meta["format"] == export_lib.ONNX_FORMAT
  assert json.loads(meta["export_config"]) == config
  assert meta["robot"] == ROBOT and json.loads(meta["residual"]) is True
  assert int(meta["observation_size"]) == 5 and int(meta["action_size"]) == 4
  assert json.loads(meta["action_scale"]) == [10.0, 20.0, 30.0, 40.0]
  assert json.loads(meta["lstm_sizes"]) == [8, 6] and float(meta["obs_clip"]) == 10.0
  # The batch dimension is dynamic.
  dims = model.graph.input[0].type.tensor_type.shape.dim
  assert dims[0].dim_param and dims[1].dim_value == 5


@pytest.mark.slow
def test_load_onnx_is_an_exported_policy(lstm_export):
  """`load_onnx` threads the carry as `load_exported` does, batched or not."""
  d, path = lstm_export
  flax, onnx_policy = export_lib.load_exported(d), export_lib.load_onnx(path)
  assert onnx_policy.config == flax.config
  scale = np.asarray(flax.config["action_scale"])
  for batch_shape in ((), (2,)):
    ca, cb = flax.init_carry(batch_shape), onnx_policy.init_carry(batch_shape)
    for obs in _observations(20, 2, 5, seed=1):
      obs = obs[0] if not batch_shape else obs
      ca, a = flax.policy_fn(ca, obs)
      cb, b = onnx_policy.policy_fn(cb, {"state": obs})
      assert b.shape == a.shape
      np.testing.assert_allclose(b / scale, np.asarray(a) / scale, rtol=0, atol=1e-5)


@pytest.mark.slow
def test_mlp_actor_has_no_carry(tmp_path):
  d = _export(tmp_path / "mlp", 5, [10.0, 20.0], policy="mlp", lstm_sizes=())
  path = _to_onnx(d, tmp_path / "mlp.onnx")
  runtime = onnxruntime.InferenceSession(path, providers=["CPUExecutionProvider"])
  assert [i.name for i in runtime.get_inputs()] == ["obs"]
  assert [o.name for o in runtime.get_outputs()] == ["action"]
  flax = export_lib.load_exported(d)
  obs = _observations(1, 4, 5)[0]
  _, mean = flax.policy_fn((), obs)
  (action,) = runtime.run(None, {"obs": obs})
  np.testing.assert_allclose(action, np.asarray(mean), rtol=1e-5, atol=1e-4)
  assert export_lib.load_onnx(path).init_carry() == ()


def _exit_line(argv) -> str:
  with pytest.raises(SystemExit) as e:
    export_lib.main(argv)
  line = e.value.code
  assert isinstance(line, str) and line.startswith("error: ") and "\n" not in line, line
  return line


def test_bad_input_is_a_one_line_error(tmp_path, monkeypatch):
  good = _export(tmp_path / "good", 5, [1.0, 2.0])
  out = str(tmp_path / "p.onnx")
  missing = str(tmp_path / "missing")
  assert _exit_line([missing, "--onnx", out]) == f"error: {missing!r} is not a directory"
  empty = tmp_path / "empty"
  empty.mkdir()
  assert "no exported policy in" in _exit_line([str(empty), "--onnx", out])
  assert "must end in .onnx" in _exit_line([good, "--onnx", str(tmp_path / "p.bin")])
  assert "no directory" in _exit_line([good, "--onnx", str(tmp_path / "nodir" / "p.onnx")])
  (tmp_path / "dir.onnx").mkdir()
  assert "is a directory" in _exit_line([good, "--onnx", str(tmp_path / "dir.onnx")])
  locked = tmp_path / "locked"
  locked.mkdir()
  os.chmod(locked, 0o500)
  try:
    if not os.access(locked, os.W_OK):  # root may write anywhere
      assert "not writable" in _exit_line([good, "--onnx", str(locked / "p.onnx")])
  finally:
    os.chmod(locked, 0o700)
  bad = _export(tmp_path / "bad", 5, [1.0, 2.0])
  with open(os.path.join(bad, "params.msgpack"), "r+b") as f:
    f.truncate(100)
  assert "cannot convert the exported policy in" in _exit_line([bad, "--onnx", out])
  # No converter installed.
  monkeypatch.setitem(__import__("sys").modules, "jax2onnx", None)
  assert _exit_line([good, "--onnx", out]) == ("error: --onnx needs jax2onnx and onnx "
                                               "(pip install jax2onnx onnx)")
  assert not os.path.exists(out)


def test_replay_refuses_a_bad_onnx_file(tmp_path):
  from train import replay as RP  # pylint: disable=g-import-not-at-top
  with pytest.raises(RP.ReplayError, match="no such ONNX file"):
    RP.load_policy(str(tmp_path / "missing.onnx"))
  junk = tmp_path / "junk.onnx"
  junk.write_bytes(b"not a model")
  with pytest.raises(RP.ReplayError, match="cannot load the exported policy"):
    RP.load_policy(str(junk))


@pytest.mark.slow
def test_replay_runs_the_onnx_file_as_the_export(tmp_path):
  """One C MuJoCo episode under the Flax export and under its ONNX file."""
  from train import replay as RP  # pylint: disable=g-import-not-at-top
  base = RP.load_policy("base")
  rep = RP.Replay(ROBOT, base, RP.policy_env_config(base, 1.0, 0.1))
  env = rep.env
  d = _export(tmp_path / "export", env.observation_size["state"][0], list(env.action_scale))
  path = _to_onnx(d, tmp_path / "policy.onnx")
  flax, onnx_policy = RP.load_policy(d), RP.load_policy(path)
  assert onnx_policy.name == "learned" and onnx_policy.residual == flax.residual
  assert onnx_policy.config == flax.config
  assert RP.policy_env_config(onnx_policy, 1.0, 0.1) == RP.policy_env_config(flax, 1.0, 0.1)
  scale = np.asarray(env.action_scale)

  def roll(policy, shadow=None, steps=12):
    """Actions and qpos of an episode of `policy`; `shadow`'s actions on the same observations,
    its carry threaded as the replay threads the policy's."""
    r = rep.with_policy(policy)
    ep = r.reset(jax.random.PRNGKey(4))
    carry = shadow.init_carry() if shadow else None
    actions, shadowed, qpos = [], [], []
    for _ in range(steps):
      actions.append(r.action(ep))
      if shadow:
        carry, a = shadow.policy_fn(carry, ep.obs)
        shadowed.append(np.asarray(a))
      r.step(ep, actions[-1])
      qpos.append(ep.data.qpos.copy())
    return np.array(actions), np.array(shadowed), np.array(qpos), ep

  a_flax, a_shadow, q_flax, ep_flax = roll(flax, shadow=onnx_policy)
  assert np.abs(a_flax / scale).max() > 1e-3  # the residual is not zero
  np.testing.assert_allclose(a_shadow / scale, a_flax / scale, rtol=0, atol=1e-5)
  # Its own episode: the C physics amplifies float32 round-off, so the states agree less closely.
  a_onnx, _, q_onnx, ep_onnx = roll(onnx_policy)
  np.testing.assert_allclose(a_onnx / scale, a_flax / scale, rtol=0, atol=1e-3)
  np.testing.assert_allclose(q_onnx, q_flax, rtol=0, atol=1e-3)
  assert (ep_onnx.done, ep_onnx.steps) == (ep_flax.done, ep_flax.steps)
