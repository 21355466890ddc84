"""train.reproduce: the plan (skip, resume, train; cached evaluations), the tables, a CPU smoke run
that resumes without retraining, and the Return of Table III checked by hand on recorded
episodes."""

import json
import os

import numpy as np
import pytest

from train import evaluator as evaluator_lib
from train import reproduce

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
TINY = ["--set", "num_envs=4", "--set", "unroll_length=8", "--set", "num_minibatches=2",
        "--set", "network.lstm_sizes=16,16", "--set", "network.policy_hidden_sizes=32",
        "--set", "network.value_hidden_sizes=32,32", "--set", "num_evals=0"]


def _fake_run(root, name, export_steps=None, checkpoints=(), config="{}"):
  d = root / "runs" / name
  d.mkdir(parents=True)
  if config is not None:
    (d / "config.json").write_text(config)
  for step in checkpoints:
    (d / "checkpoints" / str(step)).mkdir(parents=True)
  if export_steps is not None:
    (d / "export").mkdir()
    (d / "export" / "params.msgpack").write_bytes(b"params of " + name.encode())
    (d / "export" / "config.json").write_text(json.dumps({"env_steps": export_steps,
                                                          "residual": True}))
  return str(d)


def test_runs_are_skipped_resumed_or_trained_by_what_their_folder_holds(tmp_path):
  target = 32
  cases = {
      "done": (dict(export_steps=64, checkpoints=(64,)), "skip"),
      "exactly": (dict(export_steps=32), "skip"),
      "killed": (dict(checkpoints=(8, 16)), "resume"),
      "shorter_export": (dict(export_steps=16, checkpoints=(16,)), "resume"),
      "no_checkpoint_yet": (dict(), "resume"),
      "torn_config": (dict(config='{"robot": "kang'), "train"),
      "empty": (dict(config=None), "train"),
  }
  for name, (kw, want) in cases.items():
    action, why = reproduce.run_action(_fake_run(tmp_path, name, **kw), target)
    assert action == want, (name, why)
  assert reproduce.run_action(str(tmp_path / "runs" / "absent"), target)[0] == "train"
  assert "16" in reproduce.run_action(str(tmp_path / "runs" / "killed"), target)[1]
  # A torn export config (a kill while it was written) is no finished run.
  d = _fake_run(tmp_path, "torn_export", export_steps=64, checkpoints=(64,))
  with open(os.path.join(d, "export", "config.json"), "w") as f:
    f.write('{"env_st')
  assert reproduce.run_action(d, target)[0] == "resume"


def test_command_line_seeds_order_and_train_argv(tmp_path):
  opts = reproduce.parse_args(["--out", str(tmp_path), "--robots", "kangaroo,h1_2"])
  assert opts.seeds == {"resrl": (0,), "il": (0, 1, 2), "or": (0,), "bor": (0, 1, 2)}
  assert opts.compile_cache == os.path.join(str(tmp_path), "jax_cache")
  assert opts.betas == reproduce.TABLE4_BETAS and opts.episodes == 100
  names = [r.name for r in opts.runs()]
  assert len(names) == 2 * (1 + 3 + 1 + 3)
  assert names[:8] == [f"{r}_{m}_s0" for r in ("kangaroo", "h1_2")
                       for m in ("resrl", "il", "or", "bor")]  # every cell at seed 0 first
  assert reproduce.parse_seeds(["1"], ("il", "bor")) == {"il": (0,), "bor": (0,)}
  assert reproduce.parse_seeds(["bor=0,4", "il=2"], ("il", "bor", "or")) == {
      "il": (2,), "bor": (0, 4), "or": (0,)}
  for bad in (["bor=x"], ["0"], ["nosuch=1"], ["bor=9999"]):
    with pytest.raises(ValueError):
      reproduce.parse_seeds(bad, ("bor",))
  run = reproduce.Run("kangaroo", "bor", 2)
  argv = reproduce.train_argv(opts, run, "resume")
  assert argv[-1] == "--resume" and "--overwrite" not in argv
  assert argv[argv.index("--out") + 1] == os.path.join(str(tmp_path), "runs", "kangaroo_bor_s2")
  assert argv[argv.index("--beta") + 1] == "1.0" and argv[argv.index("--seed") + 1] == "2"
  assert argv[argv.index("--compile-cache") + 1] == opts.compile_cache
  assert reproduce.train_argv(opts, run, "train")[-1] == "--overwrite"
  # No evaluations during training unless --set asks for them (the curves then come from them).
  assert argv[argv.index("num_evals=0") - 1] == "--set"
  evaluated = reproduce.parse_args(["--out", str(tmp_path), "--set", "num_evals=11"])
  ev_argv = reproduce.train_argv(evaluated, run, "train")
  assert "num_evals=11" in ev_argv and "num_evals=0" not in ev_argv
  for flags, words in ((["--set", "env.beta=0.5"], "this command sets it"),
                       (["--robots", "atlas"], "is not one of"),
                       (["--betas", "0.5,3"], "lies outside"),
                       (["--episodes", "0"], "at least 1")):
    with pytest.raises(SystemExit, match=words):
      reproduce.parse_args(["--out", str(tmp_path), *flags])
  # The evaluation seeds lie apart from every training seed (s, s + 1, s + 2).
  cell = reproduce.Cell("kangaroo", "bor", 2, 0.5)
  assert cell.eval_seed == reproduce.EVAL_SEED_OFFSET + 2
  assert cell.name == "kangaroo_bor_s2_beta0.5"
  assert reproduce.Cell("kangaroo", "il", 0, 1.0, 0.01).name == "kangaroo_il_s0_beta1.0_rough0.01"


def _opts(tmp_path, *flags):
  return reproduce.parse_args(["--out", str(tmp_path), "--robots", "kangaroo", "--methods",
                               "il,bor", "--seeds", "bor=0,1", "il=0", "--num-timesteps", "32",
                               "--episodes", "2", "--betas", "0.5", "--roughness", "0.01",
                               *flags])


def test_dry_run_plans_and_touches_nothing_and_cells_follow_their_export(tmp_path, capsys):
  _fake_run(tmp_path, "kangaroo_bor_s0", export_steps=32, checkpoints=(32,))
  _fake_run(tmp_path, "kangaroo_bor_s1", checkpoints=(8,))
  before = sorted(str(p) for p in tmp_path.rglob("*"))
  argv = ["--out", str(tmp_path), "--robots", "kangaroo", "--methods", "il,bor", "--seeds",
          "bor=0,1", "il=0", "--num-timesteps", "32", "--episodes", "2", "--betas", "0.5",
          "--roughness", "0.01", "--dry-run"]
  assert reproduce.main(argv) == 0
  out = capsys.readouterr().out
  assert sorted(str(p) for p in tmp_path.rglob("*")) == before  # nothing written
  lines = {tuple(l.split()[:3]) for l in out.splitlines() if l.startswith("  train")}
  assert ("train", "kangaroo_bor_s0", "skip") in lines
  assert ("train", "kangaroo_bor_s1", "resume") in lines
  assert ("train", "kangaroo_il_s0", "train") in lines
  evals = {l.split()[1]: " ".join(l.split()[2:]) for l in out.splitlines()
           if l.startswith("  eval")}
  assert evals["kangaroo_bor_s0_beta1.0"] == "evaluate"
  assert evals["kangaroo_bor_s1_beta0.5"] == "after training"
  assert evals["kangaroo_oracle_s0_beta1.0_rough0.01"] == "evaluate"
  assert evals["kangaroo_mbc_s0_beta0.5"] == "evaluate"
  assert "kangaroo_il_s0_beta0.5" not in evals  # Table IV is MBC and BOR
  assert "1 to train, 1 to resume, 1 finished" in out

  opts = _opts(tmp_path)
  ev = reproduce.Evaluations(opts, reproduce.resolved_configs(opts))
  cell = reproduce.Cell("kangaroo", "bor", 0, 1.0)
  reproduce.write_json(reproduce.cell_path(str(tmp_path), cell),
                       {"identity": ev.identity(cell), "success_rate": 50.0})
  assert ev.status(cell) == "cached" and ev.result(cell)["success_rate"] == 50.0
  with open(tmp_path / "runs" / "kangaroo_bor_s0" / "export" / "params.msgpack", "ab") as f:
    f.write(b"retrained")  # a new export: the cell is due again
  assert ev.status(cell) == "evaluate" and ev.result(cell) is None
  with open(reproduce.cell_path(str(tmp_path), cell), "w") as f:
    f.write('{"identity": {"rob')  # a write cut short: due again, not an error
  assert ev.status(cell) == "evaluate"
  assert ev.status(reproduce.Cell("kangaroo", "bor", 1, 1.0)) == "waits"
  scripted = reproduce.Cell("kangaroo", "oracle", 0, 1.0)
  assert ev.identity(scripted)["env"] == {"contact_model": "wrench", "qp_iterations": 14}


def _fake_result(ev, cell, success, dcm, foot, ret):
  reproduce.write_json(reproduce.cell_path(ev.opts.out, cell), {
      "identity": ev.identity(cell), "success_rate": success, "dcm_tracking_cm": list(dcm),
      "foot_tracking_cm": list(foot), "return": ret, "survived_s": [5.0, 5.0]})


def test_tables_put_ours_beside_the_papers_and_aggregate_seeds(tmp_path):
  _fake_run(tmp_path, "kangaroo_bor_s0", export_steps=32)
  _fake_run(tmp_path, "kangaroo_bor_s1", export_steps=32)
  opts = _opts(tmp_path)
  ev = reproduce.Evaluations(opts, reproduce.resolved_configs(opts))
  _fake_result(ev, reproduce.Cell("kangaroo", "oracle", 0, 1.0), 100.0, (0.7, 0.2), (0.2, 0.03),
               24435.0)
  _fake_result(ev, reproduce.Cell("kangaroo", "bor", 0, 1.0), 100.0, (2.0, 0.5), (0.5, 0.1),
               21000.0)
  _fake_result(ev, reproduce.Cell("kangaroo", "bor", 1, 1.0), 90.0, (3.0, 0.7), (0.7, 0.1),
               19000.0)
  _fake_result(ev, reproduce.Cell("kangaroo", "mbc", 0, 0.5), 40.0, (9.0, 2.0), (1.1, 0.3), 8000.0)
  reproduce.tables_stage(opts, ev)
  t3 = json.load(open(tmp_path / "table3.json"))["robots"]["kangaroo"]
  assert t3["oracle"]["ours"]["dcm_cm"] == [0.7, 0.2]  # one seed: over episodes
  assert t3["oracle"]["ours"]["return_k"][0] == pytest.approx(24.435)
  bor = t3["bor"]["ours"]
  assert bor["spread"] == "seeds" and bor["seeds"] == [0, 1]
  assert bor["success"] == pytest.approx([95.0, 5.0])  # across seeds
  assert bor["dcm_cm"] == pytest.approx([2.5, 0.5]) and bor["return_k"] == pytest.approx([20, 1])
  assert t3["bor"]["paper"]["dcm_cm"] == [2.61, 0.39] and t3["il"]["ours"] is None
  md = open(tmp_path / "table3.md").read()
  assert "| Ours (BOR) | 2/2 |" in md and "2.50 ± 0.50" in md and "25.74" in md
  assert "| IL | 0/1 | - | not yet measured |" in md
  t4 = json.load(open(tmp_path / "table4.json"))["robots"]["kangaroo"]
  assert t4["0.5"]["mbc"]["ours"]["success"][0] == 40.0
  assert t4["0.5"]["mbc"]["paper"] == {"success": 50.0, "dcm_cm": 13.35, "foot_cm": 1.08}
  assert t4["1.0"]["bor"]["ours"]["dcm_cm"] == pytest.approx([2.5, 0.5])
  md4 = open(tmp_path / "table4.md").read()
  assert "| 0.5 | 40.0 (50) | not yet measured (100) |" in md4


def test_exported_actor_and_mixed_policy_give_the_exports_and_the_oracles_torques(tmp_path):
  import types
  import jax
  import jax.numpy as jnp
  from train import evaluate
  from train import export as export_lib
  from train import networks as networks_lib
  cfg = networks_lib.NetworkConfig(lstm_sizes=(8,), policy_hidden_sizes=(8,),
                                   value_hidden_sizes=(8,))
  nets = networks_lib.make_networks(cfg, {"state": (5,), "privileged_state": (7,)}, 3,
                                    (2.0, 3.0, 4.0))
  params = networks_lib.init_params(nets, jax.random.PRNGKey(1))
  stats = networks_lib.update_statistics(networks_lib.init_statistics(5),
                                         jax.random.normal(jax.random.PRNGKey(2), (16, 5)) * 3)
  export_lib.export_policy(str(tmp_path), nets, params["policy"], stats, True,
                           extra_config={"residual": True})
  loaded = export_lib.load_exported(str(tmp_path))
  networks, actor_params, config = evaluate.exported_actor(str(tmp_path))
  assert config["residual"] is True and networks.config == cfg
  policy = evaluator_lib.mixed_policy(networks)
  tau_star, tau_b = jnp.array([5.0, -1.0, 2.0]), jnp.array([1.0, 1.0, -3.0])
  carry_a, carry_b, carry_o = loaded.init_carry(), policy.init(), policy.init()
  for k in range(3):  # the recurrent carry evolves alike
    obs = jax.random.normal(jax.random.PRNGKey(10 + k), (5,))
    state = types.SimpleNamespace(obs={"state": obs},
                                  info={"oracle_torque": tau_star, "base_torque": tau_b})
    carry_a, want = loaded.policy_fn(carry_a, obs)
    carry_b, got = policy.step((jnp.array(evaluator_lib.MIX_WEIGHTS["residual"]), actor_params),
                               carry_b, state)
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-6)
    carry_o, oracle = policy.step((jnp.array(evaluator_lib.MIX_WEIGHTS["oracle"]), actor_params),
                                  carry_o, state)
    np.testing.assert_allclose(oracle + tau_b, tau_star, atol=1e-6)  # the env applies τ*
  _, direct = policy.step((jnp.array(evaluator_lib.MIX_WEIGHTS["direct"]), actor_params),
                          loaded.init_carry(), state)
  _, mean = loaded.policy_fn(loaded.init_carry(), obs)
  np.testing.assert_allclose(direct + tau_b, mean, rtol=1e-5, atol=1e-5)


def test_learning_curves_read_evaluations_else_training_episodes(tmp_path):
  from train import figures
  d = tmp_path / "runs" / "kangaroo_bor_s0"
  d.mkdir(parents=True)
  (d / "config.json").write_text(json.dumps({"episode_length": 2000, "action_repeat": 1}))
  rows = [{"update": 1, "env_steps": 4000, "episode/success": None, "episode/return": None},
          {"update": 2, "env_steps": 8000, "episode/success": 0.5, "episode/return": 3000.0}]
  (d / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows) + '{"upd')
  s = figures.learning_series(str(d))  # the torn last line is left out
  assert s["source"] == "training" and s["episodes"].tolist() == [4.0]
  assert s["success"].tolist() == [50.0] and s["return_k"].tolist() == [3.0]
  evals = [{"eval/env_steps": n, "env_steps": n, "eval/success": k / 4, "eval/length": 1000.0,
            "eval/return_no_torque": 20.0 + k} for k, n in enumerate((0, 20000, 40000))]
  with open(d / "metrics.jsonl", "a") as f:
    f.write("\n" + "".join(json.dumps(r) + "\n" for r in evals))
  s = figures.learning_series(str(d))
  assert s["source"] == "eval" and s["episodes"].tolist() == [0.0, 10.0, 20.0]
  # A 5 s episode's return without R_τ: the per-step mean times the steps survived.
  assert s["success"].tolist() == [0.0, 25.0, 50.0] and s["return_k"].tolist() == [20, 21, 22]
  x, mean, std = figures.mean_band([s, {**s, "success": s["success"] + 10}], "success")
  assert mean.tolist() == [5.0, 30.0, 55.0] and std.tolist() == [5.0, 5.0, 5.0]
  opts = _opts(tmp_path)
  drawn = figures.training_curves(opts, str(tmp_path / "curves.png"))
  assert drawn == {"kangaroo/bor": {"source": "eval", "seeds": 1}}
  assert os.path.getsize(tmp_path / "curves.png") > 10_000


# ---------------------------------------------------------------------------------------------
# Slow: the Return checked by hand. (The CPU smoke run of the whole pipeline, twice, is
# notebooks/paper_tables.ipynb's, in tests/test_notebooks.py.)


@pytest.mark.slow
def test_return_is_the_episode_sum_of_every_reward_but_r_tau():
  """paper_metrics' Return, as the reproduction evaluates it, against a hand sum of the rewards
  of the same episodes recorded step by step; and the mixed policy's Oracle applies τ*."""
  import jax
  import jax.numpy as jnp
  from train import networks as networks_lib
  from train.envs import biped

  # A tight DCM limit ends every Base episode within the recording.
  config = biped.EnvConfig(beta=1.0, episode_seconds=1.0, dcm_termination=0.05)
  env = biped.BipedEnv("kangaroo", config, residual=True)
  net_cfg = networks_lib.NetworkConfig(lstm_sizes=(16, 16), policy_hidden_sizes=(32,),
                                       value_hidden_sizes=(32, 32))
  networks = networks_lib.make_networks(net_cfg, env.observation_size, env.action_size,
                                        env.action_scale)
  actor = (networks_lib.init_params(networks, jax.random.PRNGKey(0))["policy"],
           {"state": networks_lib.init_statistics(env.observation_size["state"][0])})
  policy = evaluator_lib.mixed_policy(networks)
  n, length, key = 2, config.episode_length, jax.random.PRNGKey(reproduce.EVAL_SEED_OFFSET)
  # Every step's reward terms, done flag and torques, recorded by the evaluation itself (one
  # program): until an episode's first `done` its steps are the episode's.
  record = lambda s, new: (new.reward, new.metrics, new.done, s.info["base_torque"],
                           s.info["oracle_torque"], new.info["last_torque"])
  run = evaluator_lib.make_evaluator(env, policy, n, length, record=record)
  by_time = lambda tree: jax.tree.map(lambda x: np.swapaxes(np.asarray(x), 0, 1), tree)

  base = (jnp.zeros(3), actor)
  episodes = jax.device_get(run(base, key))
  metrics = evaluator_lib.paper_metrics(episodes, env.dt)
  reward, m, done, tau_b, tau_star, tau = by_time(episodes.trace)  # each (T, n, ...)
  done = np.asarray(done)  # (T, n)
  assert done.any(axis=0).all(), "every episode should end within the recording"
  last = done.argmax(axis=0)  # the terminating step, included in the episode
  alive = np.arange(length)[:, None] <= last[None, :]
  terms = ("dcm", "foot", "torso_rot", "smooth", "termination")
  by_hand = sum(np.where(alive, m[f"reward/{k}"], 0.0) for k in terms).sum(axis=0)  # (n,)
  np.testing.assert_allclose(metrics["return"], by_hand.mean(), rtol=1e-5)
  np.testing.assert_allclose(by_hand, np.where(alive, reward - m["reward/torque"], 0).sum(0),
                             rtol=1e-5)
  # R_τ is there, and left out: with it the sum would be larger.
  assert np.where(alive, m["reward/torque"], 0.0).sum() > 1.0
  np.testing.assert_allclose(m["reward/termination"][last, np.arange(n)], -20.0)
  # R_ξ = 20 exp(-10 ‖e_ξ‖) (Table III) from the recorded DCM error.
  np.testing.assert_allclose(m["reward/dcm"][alive], 20 * np.exp(-10 * m["dcm_error"][alive]),
                             rtol=1e-5)
  # Base applies τ_b itself; the mixed Oracle (0, 1, 1) applies τ* (the same program).
  np.testing.assert_allclose(tau[0], np.clip(tau_b[0], -env.action_scale, env.action_scale),
                             atol=1e-4)
  *_, tau_b, tau_star, tau = by_time(jax.device_get(
      run((jnp.asarray(evaluator_lib.MIX_WEIGHTS["oracle"]), actor), key)).trace)
  np.testing.assert_allclose(tau[:50], tau_star[:50], atol=1e-3)
