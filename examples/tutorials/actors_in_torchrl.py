"""Tutorial 2: `ShortcutActor` and `BestOfNActor` in place of a TorchRL policy: `env.rollout` and `Collector`.

Both read "observation" and write "action" like `torchrl.modules.Actor`, carry a `Composite` action spec, accept
any batch shape and change their test-time compute (Euler steps M, candidates N) between calls. The networks
here are untrained: this is about the wiring; tutorials 1 and 3 train them.

    python examples/tutorials/actors_in_torchrl.py
"""

from __future__ import annotations

import argparse
import logging
import time

import torch
from tensordict.nn import TensorDictSequential
from torchrl.collectors import Collector
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
from torchrl.envs import GymEnv, SerialEnv
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.modules import MLP, Actor, TanhModule

from torchrl_sorl import BestOfNActor, ShortcutActor, ShortcutNet, make_sorl_critic


def make_env() -> GymEnv:
    """The environment of "your" TorchRL code: any env with an "observation" and a bounded action works."""
    return GymEnv("Pendulum-v1")


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=200, help="environment steps per rollout")
    parser.add_argument("--frames", type=int, default=400, help="frames the Collector gathers")
    parser.add_argument("--hidden", type=int, default=64)
    args = parser.parse_args(argv)
    logging.getLogger("torchrl").setLevel(logging.WARNING)
    torch.manual_seed(0)
    env = make_env()
    env.set_seed(0)
    obs_dim, action_dim = env.observation_spec["observation"].shape[-1], env.action_spec.shape[-1]
    hidden = (args.hidden, args.hidden)

    # The code you have: a deterministic MLP actor squashed into the action bounds, and a rollout.
    mlp_policy = TensorDictSequential(
        Actor(MLP(in_features=obs_dim, out_features=action_dim, num_cells=list(hidden)), in_keys=["observation"],
              out_keys=["param"]),
        TanhModule(in_keys=["param"], out_keys=["action"], spec=env.action_spec),
    )
    rollout = env.rollout(args.steps, mlp_policy)
    print(f"MLP actor:        rollout {rollout.batch_size}, action range "
          f"[{rollout['action'].min():.2f}, {rollout['action'].max():.2f}]")

    # 1. The swap: same keys, same spec, a shortcut model that samples in `num_steps` Euler steps.
    actor = ShortcutActor(ShortcutNet(obs_dim, action_dim, hidden_sizes=hidden), spec=env.action_spec, num_steps=4)
    rollout = env.rollout(args.steps, actor)
    print(f"ShortcutActor:    rollout {rollout.batch_size}, action range "
          f"[{rollout['action'].min():.2f}, {rollout['action'].max():.2f}], spec keys {list(actor.spec.keys())}")

    # 2. Exploration types: RANDOM (or none set) draws the flow's start noise; DETERMINISTIC starts it at zero,
    #    so the action is repeatable (as TorchRL's DiffusionActor). deterministic="sample" always samples.
    env.set_seed(1)
    first_obs = env.reset()
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        same = torch.equal(actor(first_obs.clone())["action"], actor(first_obs.clone())["action"])
    with set_exploration_type(ExplorationType.RANDOM):
        differ = not torch.equal(actor(first_obs.clone())["action"], actor(first_obs.clone())["action"])
    print(f"DETERMINISTIC repeats the action: {same}; RANDOM draws a new one: {differ}")

    # 3. Test-time compute between calls: M Euler steps (sequential) and best-of-N with a critic (parallel).
    critic = make_sorl_critic(obs_dim, action_dim, hidden_sizes=hidden)  # a trained one: BestOfNActor.from_loss
    best_of_n = BestOfNActor(actor, critic, num_samples=16)
    obs = env.reset()
    for num_steps, num_samples in ((1, 1), (8, 1), (4, 16), (8, 64)):
        best_of_n.num_samples = num_samples
        with actor.steps(num_steps), torch.no_grad():
            best_of_n(obs.clone())  # warm-up, so that the timing below is a steady-state call
            start = time.perf_counter()
            out = best_of_n(obs.clone())
            ms = 1e3 * (time.perf_counter() - start)
        print(f"M={num_steps} N={num_samples:2d}: action {out['action'].item():+.2f}, "
              f"chosen Q {out['chosen_action_value'].item():+.3f}, {ms:.1f} ms per call")

    # 4. Batched environments: one policy call acts for every copy (batch [num_envs]).
    batched = SerialEnv(2, make_env)
    batched.set_seed(0)
    with torch.no_grad():
        rollout = batched.rollout(args.steps // 4, best_of_n)
    print(f"SerialEnv(2) + BestOfNActor: rollout {rollout.batch_size}, "
          f"chosen_action_value {tuple(rollout['chosen_action_value'].shape)}")
    batched.close()

    # 5. A Collector filling a replay buffer, as in any TorchRL training script (e.g. online fine-tuning).
    actor.num_steps = 2
    buffer = TensorDictReplayBuffer(storage=LazyTensorStorage(args.frames), batch_size=32)
    collector = Collector(
        make_env, actor, frames_per_batch=args.frames // 4, total_frames=args.frames,
        auto_register_policy_transforms=False,  # torchrl 0.15 warns unless this is given explicitly
    )
    for i, batch in enumerate(collector):
        buffer.extend(batch.reshape(-1))
        print(f"Collector batch {i}: {batch.batch_size}, mean reward {batch['next', 'reward'].mean():.2f}")
    collector.shutdown()
    print(f"replay buffer holds {len(buffer)} transitions; a sample: {buffer.sample().batch_size}")
    env.close()


if __name__ == "__main__":
    main()
