"""Tutorial 1: `SORLLoss` with a TorchRL replay buffer, in a training loop of your own.

Offline data: transitions of a uniformly random policy on Pendulum-v1, collected with `env.rollout` into a
`TensorDictReplayBuffer`. SORL trains on them; the trained actor is then evaluated at several step counts and with best-of-N.

    python examples/tutorials/loss_in_your_loop.py                      # the run shown on the site
    python examples/tutorials/loss_in_your_loop.py --updates 20 --episodes 2 --hidden 16   # seconds
"""

from __future__ import annotations

import argparse
import logging
import time

import torch
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
from torchrl.envs import GymEnv
from torchrl.envs.utils import ExplorationType, set_exploration_type

from torchrl_sorl import BestOfNActor, ShortcutActor, ShortcutNet, SORLLoss, make_sorl_critic
from torchrl_sorl.trainer import SORLUpdater

EPISODE_STEPS = 200  # Pendulum-v1's time limit


def collect_random_data(env: GymEnv, num_episodes: int) -> TensorDictReplayBuffer:
    """A replay buffer of `num_episodes` random-policy episodes, in TorchRL's usual transition layout."""
    buffer = TensorDictReplayBuffer(storage=LazyTensorStorage(num_episodes * EPISODE_STEPS), batch_size=256)
    for _ in range(num_episodes):
        buffer.extend(env.rollout(EPISODE_STEPS))  # no policy: actions drawn from env.action_spec
    return buffer


def average_return(env: GymEnv, policy, num_episodes: int) -> float:
    """Mean undiscounted return of `policy` over `num_episodes` episodes (noise sampled, no gradients)."""
    with set_exploration_type(ExplorationType.RANDOM), torch.no_grad():
        returns = [env.rollout(EPISODE_STEPS, policy)["next", "reward"].sum().item() for _ in range(num_episodes)]
    return sum(returns) / len(returns)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=50, help="random-policy episodes in the dataset")
    parser.add_argument("--updates", type=int, default=3000, help="gradient updates")
    parser.add_argument("--hidden", type=int, default=128, help="width of the 3-layer actor and critic MLPs")
    parser.add_argument("--eval-episodes", type=int, default=5)
    args = parser.parse_args(argv)
    logging.getLogger("torchrl").setLevel(logging.WARNING)  # no storage-initialisation notices
    torch.manual_seed(0)
    env = GymEnv("Pendulum-v1")
    env.set_seed(0)

    # 1. Offline data: any TensorDictReplayBuffer whose samples hold observation, action and
    #    ("next", "observation" / "reward" / "done" / "terminated").
    buffer = collect_random_data(env, args.episodes)
    batch = buffer.sample()
    keys = sorted(key if isinstance(key, str) else ".".join(key) for key in batch.keys(True, True))
    print(f"dataset: {len(buffer)} transitions; a batch of {batch.batch_size[0]} has {keys}")

    # 2. Actor, critic ensemble and loss. The actor samples in [-1, 1] and maps onto the spec's bounds
    #    (Pendulum's torque is in [-2, 2]); SORLLoss maps the dataset's actions the other way.
    obs_dim, action_dim = env.observation_spec["observation"].shape[-1], env.action_spec.shape[-1]
    hidden = (args.hidden,) * 3
    actor = ShortcutActor(ShortcutNet(obs_dim, action_dim, hidden_sizes=hidden), spec=env.action_spec, num_steps=4)
    loss = SORLLoss(actor, make_sorl_critic(obs_dim, action_dim, hidden_sizes=hidden))
    loss.make_value_estimator(gamma=0.99)
    # Other key names in your buffer? e.g. loss.set_keys(reward="my_reward", terminated="my_terminated")

    # 3. The loop: SORLUpdater holds the optimisers and the target-network updater and runs one reference
    #    update per call (critic step, actor step, Polyak update of both targets).
    updater = SORLUpdater(loss, lr=1e-3)
    print(f"before training: return {average_return(env, actor, args.eval_episodes):8.1f} (M=4, N=1)")
    log_every = max(args.updates // 6, 1)
    start = time.perf_counter()
    for step in range(1, args.updates + 1):
        metrics = updater.step(buffer.sample())
        if step % log_every == 0 or step == args.updates:
            print(
                f"update {step:5d}  critic loss {metrics['critic/loss'].item():8.3f}  "
                f"Q(data) {metrics['critic/q_data_mean'].item():8.2f}  "
                f"flow mse {metrics['actor/flow_mse'].item():.3f}  "
                f"Q(policy) {metrics['actor/q_policy_mean'].item():8.2f}"
            )
    print(f"{args.updates} updates in {time.perf_counter() - start:.0f} s")

    # 4. The generic TorchRL interface: loss(batch) returns every summable loss_* term plus diagnostics.
    terms = loss(buffer.sample())
    print("loss(batch) terms:", sorted(k for k in terms.keys() if k.startswith("loss_")))

    # 5. Sequential test-time scaling: the same trained actor at 1, 2, 4 and 8 Euler steps.
    for num_steps in (1, 2, 4, 8):
        with actor.steps(num_steps):
            print(f"after training: return {average_return(env, actor, args.eval_episodes):8.1f} (M={num_steps}, N=1)")
    # ... and parallel scaling: best of 8 candidates, ranked by the trained critic ensemble.
    best_of_8 = BestOfNActor.from_loss(loss, num_samples=8)
    for num_steps in (1, 4):
        with actor.steps(num_steps):
            print(f"after training: return {average_return(env, best_of_8, args.eval_episodes):8.1f} (M={num_steps}, N=8)")
    env.close()


if __name__ == "__main__":
    main()
