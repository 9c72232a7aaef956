"""Train the adaptation module (RMA phase 2, the oracle's quantities as the teacher).

    python training/train_adaptation.py --seed 1 --out-dir runs/adaptation/seed1
    python training/train_adaptation.py --seed 1 --save-to training/models/adaptation

Supervised regression on rollouts of the training seeds (``SEEDS["training"]``, never a held-out
seed): each step, every robot's :class:`formation_env.learned.History` window is an input and
the env's privileged ``payload`` and ``friction_torque - disturbance_torque`` (what the oracle
feeds forward) the target.  Round 0 rolls out the observer (:class:`AdaptivePolicy` without a
module); each further ``--dagger`` round rolls out the student trained so far and trains again
on everything (DAgger, Ross et al. 2011), so the module sees its own states.  The run evaluates
the student on ``--eval-episodes`` held-out episodes and writes ``<out-dir>/config.json``,
``weights.npz`` (plain arrays; no pickle) and ``eval.json``.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from formation_env.learned import adaptation  # noqa: E402


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--scenario", default="paper_disturbed", help="scenario to train on")
    p.add_argument("--seed", type=int, default=1,
                   help="training seed: network init, minibatches and the training episodes "
                        "(episode seeds start at 1000 * seed in SEEDS['training'])")
    p.add_argument("--length", type=int, default=40, help="history window H [steps]")
    p.add_argument("--hidden", default="128,128", help="hidden layer widths (tanh)")
    p.add_argument("--episodes", type=int, default=48, help="training episodes per round")
    p.add_argument("--dagger", type=int, default=1, help="rounds rolled out by the student")
    p.add_argument("--epochs", type=int, default=30, help="epochs per round")
    p.add_argument("--batch-size", type=int, default=1024, help="minibatch size")
    p.add_argument("--lr", type=float, default=1e-3, help="Adam learning rate")
    p.add_argument("--loss", choices=("mse", "relative"), default="relative",
                   help="mse: plain squared error; relative: each sample's lumped error over "
                        "the observer's error at that sample (plus --rel-eps), so the settled "
                        "steps, where the observer is already close, weigh as much as the "
                        "transients")
    p.add_argument("--rel-eps", type=float, default=0.002,
                   help="floor of the observer's error in the relative loss [N m]")
    p.add_argument("--out-dir", default="runs/adaptation", help="where the model goes")
    p.add_argument("--save-to", default="", help="copy the model here too")
    p.add_argument("--eval-episodes", type=int, default=100,
                   help="held-out episodes (seeds 30000...) to evaluate on; 0: none")
    p.add_argument("--torch-threads", type=int, default=1, help="torch.set_num_threads")
    args = p.parse_args(argv)
    if not 0 <= args.seed < 10:
        raise ValueError(f"--seed: expected 0..9 (1000 training episodes each), got {args.seed}")
    return args


def collect(policy, scenario, seeds) -> tuple[np.ndarray, np.ndarray]:
    """Windows ``(S, H, F)`` float32 and targets ``(S, 3)`` (payload, lumped right, left) of
    every robot and step of one episode per seed, rolled out by ``policy``."""
    from formation_env.envs.batched import BatchedFormationEnv

    env = BatchedFormationEnv(scenario, len(seeds))
    obs, _ = env.reset(seed=int(seeds[0]))
    policy.reset(len(seeds))
    xs, ys = [], []
    running = np.ones(len(seeds), bool)
    for _ in range(env.max_cycles):
        info = env.privileged()  # of the episode that obs belongs to
        target = np.concatenate([info["payload"][..., None],
                                 info["friction_torque"] - info["disturbance_torque"]], -1)
        act = policy.act(obs)
        keep = running
        xs.append(policy.history.window[keep].astype(np.float32).reshape(
            (-1,) + policy.history.window.shape[-2:]))
        ys.append(target[keep].reshape(-1, 3))
        obs, _, term, trunc, _ = env.step(act)
        done = term | trunc
        if done.any():
            policy.reset_envs(np.flatnonzero(done))
        running &= ~done
        if not running.any():
            break
    return np.concatenate(xs), np.concatenate(ys)


def train(x, y, args, seed, log=print) -> dict:
    """Fit the MLP of :class:`AdaptationModule` to windows ``x`` and targets ``y``; returns its
    weights (numpy arrays)."""
    import torch

    torch.manual_seed(seed)
    flat = x.reshape(len(x), -1).astype(np.float64)
    raw = x[:, -1, 0:2].astype(np.float64)
    target = np.concatenate([y[:, :1], y[:, 1:] - raw], -1)  # lumped: a correction of raw
    x_mean, x_std = flat.mean(0), flat.std(0) + 1e-6
    y_mean, y_std = target.mean(0), target.std(0) + 1e-9
    X = torch.tensor((flat - x_mean) / x_std, dtype=torch.float32)
    Y = torch.tensor((target - y_mean) / y_std, dtype=torch.float32)
    weight = np.ones_like(target)
    if args.loss == "relative":  # per sample: over the observer's own error there
        rel = 1.0 / (target[:, 1:] ** 2 + args.rel_eps**2)
        weight[:, 1:] = rel / rel.mean(0)
    Wt = torch.tensor(weight, dtype=torch.float32)
    widths = [X.shape[1]] + [int(h) for h in args.hidden.split(",") if h] + [3]
    layers = []
    for k in range(len(widths) - 1):
        layers.append(torch.nn.Linear(widths[k], widths[k + 1]))
        if k < len(widths) - 2:
            layers.append(torch.nn.Tanh())
    net = torch.nn.Sequential(*layers)
    with torch.no_grad():  # start at the observer: zero correction, mean payload
        net[-1].weight.zero_()
        net[-1].bias.zero_()
    opt = torch.optim.Adam(net.parameters(), lr=args.lr)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, args.epochs)
    gen = torch.Generator().manual_seed(seed)
    for epoch in range(args.epochs):
        perm = torch.randperm(len(X), generator=gen)
        total = 0.0
        for i in range(0, len(X), args.batch_size):
            idx = perm[i:i + args.batch_size]
            loss = torch.mean(Wt[idx] * (net(X[idx]) - Y[idx]) ** 2)
            opt.zero_grad()
            loss.backward()
            opt.step()
            total += loss.item() * len(idx)
        sched.step()
        if epoch % 10 == 0 or epoch == args.epochs - 1:
            with torch.no_grad():
                per = torch.mean(Wt[:20000] * (net(X[:20000]) - Y[:20000]) ** 2, 0).tolist()
            log(f"  epoch {epoch}: mse (normalised) {total / len(X):.4f}, per output "
                + ", ".join(f"{v:.3f}" for v in per))
    weights = dict(x_mean=x_mean, x_std=x_std, y_mean=y_mean, y_std=y_std)
    linear = [m for m in net if isinstance(m, torch.nn.Linear)]
    for k, m in enumerate(linear):
        weights[f"W{k}"] = m.weight.detach().double().numpy().T.copy()
        weights[f"b{k}"] = m.bias.detach().double().numpy().copy()
    return weights


def save(directory, weights, config) -> None:
    """``weights.npz`` then ``config.json`` (last), each written atomically."""
    from training import checkpoints

    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    digest = checkpoints.atomic_write(directory / "weights.npz",
                                      lambda f: np.savez(f, **weights))
    cfg = {**config, "weights_sha256": digest}
    checkpoints.atomic_write(directory / "config.json",
                             lambda f: f.write((json.dumps(cfg, indent=1) + "\n").encode()))


def main(argv=None):
    args = parse_args(argv)
    import torch

    torch.set_num_threads(args.torch_threads)
    from formation_env.analysis.stats import SEEDS
    from formation_env.scenario import load_scenario

    sc = load_scenario(args.scenario)
    start = time.time()
    first = SEEDS["training"][0] + 1000 * args.seed
    policy = adaptation.AdaptivePolicy(sc, length=args.length)
    gains = policy.gains
    xs, ys, weights = [], [], None
    for rnd in range(args.dagger + 1):
        seeds = range(first + rnd * args.episodes, first + (rnd + 1) * args.episodes)
        x, y = collect(policy, sc, seeds)
        xs.append(x)
        ys.append(y)
        print(f"round {rnd}: {len(x)} samples from seeds {seeds.start}-{seeds.stop - 1} "
              f"({time.time() - start:.0f} s)", flush=True)
        weights = train(np.concatenate(xs), np.concatenate(ys), args, args.seed + 100 * rnd)
        module = adaptation.AdaptationModule(weights, args.length)
        policy = adaptation.AdaptivePolicy(sc, module, gains)
    config = dict(kind="adaptation", format=adaptation.FORMAT, scenario=args.scenario,
                  length=args.length, hidden=args.hidden, gains=gains,
                  step_features=list(adaptation.STEP_FEATURES),
                  outputs=list(adaptation.OUTPUTS), args=vars(args),
                  train_seconds=time.time() - start)
    save(args.out_dir, weights, config)
    if args.save_to:
        save(args.save_to, weights, config)
    print(f"trained in {time.time() - start:.0f} s; saved {args.out_dir}", flush=True)
    if args.eval_episodes:
        from formation_env.analysis import stats
        from training import learning_eval

        seeds = range(learning_eval.HELD_OUT.start, learning_eval.HELD_OUT.start
                      + args.eval_episodes)
        f = learning_eval.figures(adaptation.load_adaptive_policy(args.out_dir, sc), sc, seeds)
        out = {k: np.asarray(v, float).tolist() for k, v in f.items()}
        Path(args.out_dir, "eval.json").write_text(json.dumps(out) + "\n")
        print(f"held-out IQM rejection_score {stats.iqm(f['rejection_score']) * 1e3:.3f} mm, "
              f"settled formation RMS {stats.iqm(f['settled_formation_rms']) * 1e3:.3f} mm",
              flush=True)


if __name__ == "__main__":
    main()
