"""Benchmark: evaluation throughput (env steps per second) of OGBenchVectorEnv against a SerialEnv of single envs.

The yardstick is TorchRL's ``SerialEnv`` over ``make_ogbench_env``'s single envs (the batched env before
``OGBenchVectorEnv``), timed in the same run, interleaved, on the same seeded evaluation with a zero-action
policy (every episode runs to OGBench's step limit, so both do the same steps). Each round runs both; the median
of ``--rounds`` counts. The ratio is the portable figure.

    python benchmarks/env_throughput.py --task pointmaze-medium-navigate-singletask-task3-v0 --num-envs 50
"""

from __future__ import annotations

import argparse
import datetime
import functools
import statistics
import sys
import time
from pathlib import Path

import torch
from tensordict import TensorDictBase
from torchrl.envs import SerialEnv

from torchrl_sorl.data.ogbench import ogbench_env_id
from torchrl_sorl.envs import _make_single_env, episode_limit, make_ogbench_env
from torchrl_sorl.evaluation import evaluate_policy

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import cpu_model, exit_if_parse_only, report  # noqa: E402  (not a package)


def zero_policy(action_dim: int):
    def act(td: TensorDictBase) -> TensorDictBase:
        return td.set("action", torch.zeros(*td.batch_size, action_dim))

    return act


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--task", default="pointmaze-medium-navigate-singletask-task3-v0")
    parser.add_argument("--num-envs", type=int, default=50)
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--markdown", default=None, help="append the result table to this file")
    parser.add_argument("--parse-only", action="store_true", help="check the arguments and exit")
    args = parser.parse_args()
    exit_if_parse_only(args)
    torch.set_num_threads(1)
    envs = {"SerialEnv (yardstick)": SerialEnv(args.num_envs, functools.partial(
                _make_single_env, ogbench_env_id(args.task), None, False)),
            "OGBenchVectorEnv": make_ogbench_env(args.task, num_envs=args.num_envs)}
    policy = zero_policy(envs["OGBenchVectorEnv"].action_spec.shape[-1])
    steps = args.num_envs * episode_limit(args.task)
    rates: dict[str, list[float]] = {name: [] for name in envs}
    for _ in range(args.rounds):
        for name, env in envs.items():
            start = time.perf_counter()
            evaluate_policy(policy, env, num_episodes=args.num_envs, seed=0)
            rates[name].append(steps / (time.perf_counter() - start))
    yardstick = statistics.median(rates["SerialEnv (yardstick)"])
    lines = [f"### {datetime.datetime.now(datetime.timezone.utc):%Y-%m-%d %H:%M} UTC: {cpu_model()}, torch "
             f"{torch.__version__}, 1 torch thread; {args.task}, {args.num_envs} copies, one episode each to the "
             f"limit ({steps} env steps per evaluation), median of {args.rounds} rounds", "",
             "| env | env steps/s | ratio to SerialEnv |", "|---|---|---|"]
    for name, values in rates.items():
        rate = statistics.median(values)
        lines.append(f"| {name} | {rate:,.0f} | {rate / yardstick:.2f} |")
    report(lines, args.markdown)


if __name__ == "__main__":
    main()
