"""Generate OGBench datasets locally with the oracles that ship in the ``ogbench`` package.

Procedure and defaults follow the OGBench authors' ``data_gen_scripts`` (``generate_manipspace.py``,
``generate_locomaze.py`` and ``commands.sh`` of ogbench 1.2.2):

* manipulation ``play`` (cube-*, scene, puzzle-*): plan oracles with action noise 0.1 and noise
  smoothing 0.5, a new task whenever the oracle finishes one, 1000 episodes of 1001 steps (3000
  or 5000 for the larger cube and puzzle sets); scene episodes where the cube leaves the visible
  area are redrawn;
* pointmaze ``navigate``: unit direction to the env's oracle subgoal plus Gaussian noise (0.5 in
  ``commands.sh``; the script's flag default is 0.2), clipped to [-1, 1], a new vertex-cell goal each
  time the current one is reached, 1000 episodes of 1001 steps (giant: 500 of 2001);
* plus ``num_episodes // 10`` (at least 1) validation episodes written to ``<out>-val.npz``.

Every episode gets its own seed (``seed`` and the episode number), so the data do not depend on the
number of worker processes. Files are written to a temporary name and renamed into place.
"""

from __future__ import annotations

import logging
import multiprocessing as mp
import os
import tempfile
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from tqdm.auto import tqdm

from torchrl_sorl.data.ogbench import make_env, quiet_ogbench

logger = logging.getLogger(__name__)

MANIPULATION = ("cube", "scene", "puzzle")
CUBE_STACK_PROB = {"single": (0.0, 0.0), "double": (0.0, 0.25), "triple": (0.05, 0.35),
                   "quadruple": (0.1, 0.5), "octuple": (0.0, 0.35)}  # fmt: skip


@dataclass(frozen=True)
class GenerationConfig:
    """What to generate: an OGBench dataset name split into env and dataset type, plus settings.

    >>> GenerationConfig.from_name("cube-single-play-v0").env_name
    'cube-single-v0'
    """

    dataset_name: str
    env_name: str
    dataset_type: str
    max_episode_steps: int = 1001
    noise: float = 0.1
    noise_smoothing: float = 0.5

    @classmethod
    def from_name(cls, dataset_name: str, **overrides: object) -> GenerationConfig:
        splits = dataset_name.split("-")
        if len(splits) < 3:
            raise ValueError(f"not an OGBench dataset name: {dataset_name!r}")
        env_name = "-".join(splits[:-2] + splits[-1:])
        dataset_type = splits[-2]
        if splits[0] in MANIPULATION and dataset_type == "play":
            defaults = {"noise": 0.1}
        elif splits[0] == "pointmaze" and dataset_type == "navigate":
            defaults = {"noise": 0.5, "max_episode_steps": 2001 if "giant" in splits else 1001}
        else:
            raise ValueError(
                f"cannot generate {dataset_name!r}: supported are manipulation 'play' datasets "
                f"({', '.join(MANIPULATION)}) and 'pointmaze-*-navigate-v0'"
            )
        defaults.update({k: v for k, v in overrides.items() if v is not None})
        return cls(
            dataset_name=dataset_name, env_name=env_name, dataset_type=dataset_type, **defaults
        )

    def __post_init__(self) -> None:
        steps = self.max_episode_steps
        if isinstance(steps, bool) or not isinstance(steps, int) or steps < 1:
            raise ValueError(
                f"max_episode_steps must be an integer >= 1 (an episode must end), got {steps!r}"
            )

    @property
    def is_maze(self) -> bool:
        return self.env_name.startswith("pointmaze")


#: Episode counts that differ from 1000 in OGBench's ``commands.sh``.
NUM_EPISODES = {"cube-triple-play-v0": 3000, "cube-quadruple-play-v0": 5000,
                "puzzle-4x5-play-v0": 3000, "puzzle-4x6-play-v0": 5000,
                "pointmaze-giant-navigate-v0": 500}  # fmt: skip


def default_num_episodes(dataset_name: str) -> int:
    """OGBench's episode count for a dataset (``commands.sh``).

    >>> default_num_episodes("pointmaze-giant-navigate-v0"), default_num_episodes("scene-play-v0")
    (500, 1000)
    """
    return NUM_EPISODES.get(dataset_name, 1000)


def _make_env(config: GenerationConfig):
    kwargs = {} if config.is_maze else {"mode": "data_collection"}
    return make_env(
        config.env_name,
        terminate_at_goal=False,
        max_episode_steps=config.max_episode_steps,
        **kwargs,
    )


def _plan_oracles(env, config: GenerationConfig) -> dict:
    from ogbench.manipspace.oracles.plan.button_plan import ButtonPlanOracle
    from ogbench.manipspace.oracles.plan.cube_plan import CubePlanOracle
    from ogbench.manipspace.oracles.plan.drawer_plan import DrawerPlanOracle
    from ogbench.manipspace.oracles.plan.window_plan import WindowPlanOracle

    kw = {"env": env, "noise": config.noise, "noise_smoothing": config.noise_smoothing}
    if config.env_name.startswith("cube"):
        return {"cube": CubePlanOracle(**kw)}
    if config.env_name.startswith("scene"):
        return {
            "cube": CubePlanOracle(**kw),
            "button": ButtonPlanOracle(**kw),
            "drawer": DrawerPlanOracle(**kw),
            "window": WindowPlanOracle(**kw),
        }
    return {"button": ButtonPlanOracle(**kw, gripper_always_closed=True)}


def _maze_cells(maze_map: np.ndarray) -> tuple[list, list]:
    """Free cells, and free cells that are not straight hallway segments (goal candidates)."""
    free = [(i, j) for i, j in zip(*np.nonzero(maze_map == 0), strict=True)]
    vertices = []
    for i, j in free:
        vertical = maze_map[i - 1, j] == 0 and maze_map[i + 1, j] == 0
        horizontal = maze_map[i, j - 1] == 0 and maze_map[i, j + 1] == 0
        walls_lr = maze_map[i, j - 1] == 1 and maze_map[i, j + 1] == 1
        walls_ud = maze_map[i - 1, j] == 1 and maze_map[i + 1, j] == 1
        if not ((vertical and walls_lr) or (horizontal and walls_ud)):
            vertices.append((int(i), int(j)))
    return [(int(i), int(j)) for i, j in free], vertices


def _scene_healthy(qpos: np.ndarray) -> bool:
    """The cube stays visible: not too far right, and far left only inside the drawer."""
    xyz = qpos[:, 14:17]
    too_right = (xyz[:, 1] >= 0.29).any()
    lost_left = ((xyz[:, 1] <= -0.3) & ((xyz[:, 2] < 0.06) | (xyz[:, 2] > 0.08))).any()
    return not (too_right or lost_left)


class _Worker:
    """One environment (and its oracles) per process; ``episode(seed)`` returns one trajectory."""

    def __init__(self, config: GenerationConfig):
        self.config = config
        self.env = _make_env(config)
        if config.is_maze:
            self.cells, self.goal_cells = _maze_cells(self.env.unwrapped.maze_map)
        else:
            self.oracles = _plan_oracles(self.env, config)

    def episode(self, seed: int) -> dict[str, np.ndarray]:
        with quiet_ogbench():
            return self._episode(seed)

    def _episode(self, seed: int) -> dict[str, np.ndarray]:
        np.random.seed(seed)  # noqa: NPY002  (ogbench's oracles draw from the global generator)
        rng = np.random.default_rng(seed)
        if self.config.is_maze:
            return self._maze_episode(rng, seed)
        for attempt in range(100):
            steps = self._manip_episode(rng, seed if attempt == 0 else None)
            if not self.config.env_name.startswith("scene") or _scene_healthy(steps["qpos"]):
                return steps
            logger.debug("unhealthy scene episode (seed %d), redrawing", seed)
        raise RuntimeError(f"no healthy scene episode in 100 attempts (seed {seed})")

    def _manip_episode(self, rng: np.random.Generator, seed: int | None) -> dict[str, np.ndarray]:
        env = self.env
        ob, info = env.reset(seed=seed)
        low, high = next(
            (v for k, v in CUBE_STACK_PROB.items() if k in self.config.env_name), (0.5, 0.5)
        )
        p_stack = rng.uniform(low, high) if low < high else low
        oracle = self.oracles[info["privileged/target_task"]]
        oracle.reset(ob, info)
        rows = _Rows(with_buttons=hasattr(env.unwrapped, "_cur_button_states"))
        done = False
        while not done:
            action = np.clip(np.asarray(oracle.select_action(ob, info)), -1, 1)
            next_ob, _, terminated, truncated, info = env.step(action)
            done = terminated or truncated
            if oracle.done:
                oracle_ob, oracle_info = env.unwrapped.set_new_target(p_stack=p_stack)
                oracle = self.oracles[oracle_info["privileged/target_task"]]
                oracle.reset(oracle_ob, oracle_info)
            rows.add(ob, action, done, info)
            ob = next_ob
        return rows.arrays()

    def _maze_episode(self, rng: np.random.Generator, seed: int) -> dict[str, np.ndarray]:
        env, base = self.env, self.env.unwrapped
        init_ij = self.cells[rng.integers(len(self.cells))]
        goal_ij = self.goal_cells[rng.integers(len(self.goal_cells))]
        ob, _ = env.reset(
            seed=seed, options={"task_info": {"init_ij": init_ij, "goal_ij": goal_ij}}
        )
        rows = _Rows(with_buttons=False)
        done = False
        while not done:
            xy = base.get_xy()
            subgoal_xy, _ = base.get_oracle_subgoal(xy, base.cur_goal_xy)
            direction = (subgoal_xy - xy) / (np.linalg.norm(subgoal_xy - xy) + 1e-6)
            action = np.clip(direction + rng.normal(0.0, self.config.noise, 2), -1, 1)
            next_ob, _, terminated, truncated, info = env.step(action)
            done = terminated or truncated
            if info["success"]:
                base.set_goal(self.goal_cells[rng.integers(len(self.goal_cells))])
            rows.add(ob, action, done, info)
            ob = next_ob
        return rows.arrays()


class _Rows:
    """Per-step records in OGBench's file layout (state before the step, from ``info['prev_*']``)."""

    def __init__(self, with_buttons: bool):
        self.keys = ["observations", "actions", "terminals", "qpos", "qvel"]
        self.keys += ["button_states"] if with_buttons else []
        self.data: dict[str, list] = {k: [] for k in self.keys}

    def add(self, ob: np.ndarray, action: np.ndarray, done: bool, info: dict) -> None:
        values = {"observations": ob, "actions": action, "terminals": done}
        for key in self.keys[3:]:
            values[key] = info[f"prev_{key}"]
        for key in self.keys:
            self.data[key].append(values[key])

    def arrays(self) -> dict[str, np.ndarray]:
        return {k: np.asarray(v) for k, v in self.data.items()}


_WORKER: _Worker | None = None


def _exit_with_parent(parent_pid: int, interval: float = 0.5) -> None:
    """End this worker process as soon as ``parent_pid`` is no longer its parent (killed, crashed).

    A pool cleans up its workers only when the parent exits normally; after ``kill -9`` they would generate on
    (forever, with a long episode limit). A daemon thread polls ``os.getppid()``, which works on every POSIX
    platform and needs no cooperation from the episode loop.
    """

    def watch() -> None:
        while os.getppid() == parent_pid:
            time.sleep(interval)
        os._exit(1)

    threading.Thread(target=watch, name="exit-with-parent", daemon=True).start()


def _init_worker(config: GenerationConfig, parent_pid: int | None = None) -> None:
    global _WORKER
    if parent_pid is not None:
        _exit_with_parent(parent_pid)
    os.environ.setdefault("MUJOCO_GL", "egl")
    _WORKER = _Worker(config)


def _run_episode(seed: int) -> dict[str, np.ndarray]:
    assert _WORKER is not None
    return _WORKER.episode(seed)


def _episodes(config: GenerationConfig, seeds: list[int], num_workers: int) -> Iterator[dict]:
    if num_workers <= 1:
        _init_worker(config)
        yield from map(_run_episode, seeds)
        return
    ctx = mp.get_context("spawn")  # MuJoCo/EGL state must not be forked
    with ctx.Pool(num_workers, initializer=_init_worker, initargs=(config, os.getpid())) as pool:
        yield from pool.imap(_run_episode, seeds)


FILE_DTYPES = {"observations": np.float32, "actions": np.float32, "terminals": bool,
               "qpos": np.float32, "qvel": np.float32, "button_states": np.int64}  # fmt: skip


def save_npz_atomic(path: str | Path, arrays: dict[str, np.ndarray]) -> Path:
    """``np.savez_compressed`` to a temporary file beside ``path``, then rename it into place.

    >>> p = save_npz_atomic(Path(tempfile.mkdtemp()) / "x.npz", {"a": np.zeros(2)})
    >>> sorted(np.load(p).files)
    ['a']
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as file:
            np.savez_compressed(file, **arrays)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


def _concat(episodes: list[dict[str, np.ndarray]]) -> dict[str, np.ndarray]:
    return {k: np.concatenate([e[k] for e in episodes]).astype(FILE_DTYPES[k]) for k in episodes[0]}


def generate_ogbench_dataset(
    dataset_name: str,
    out_path: str | Path,
    *,
    num_episodes: int | None = None,
    num_val_episodes: int | None = None,
    max_episode_steps: int | None = None,
    seed: int = 0,
    num_workers: int = 1,
    noise: float | None = None,
    noise_smoothing: float | None = None,
    progress: bool = True,
) -> tuple[Path, Path]:
    """Generate ``dataset_name`` (e.g. ``cube-single-play-v0``) into ``out_path`` and ``-val.npz``.

    ``None`` means OGBench's default (see the module docstring). Returns ``(train, val)`` paths,
    readable by ``ogbench.make_env_and_datasets(name, dataset_path=train)`` and :func:`load_ogbench`.

    >>> generate_ogbench_dataset("pointmaze-medium-navigate-v0", "/tmp/pm.npz",
    ...                          num_episodes=2, max_episode_steps=50)  # doctest: +SKIP
    (PosixPath('/tmp/pm.npz'), PosixPath('/tmp/pm-val.npz'))
    """
    config = GenerationConfig.from_name(
        dataset_name,
        max_episode_steps=max_episode_steps,
        noise=noise,
        noise_smoothing=noise_smoothing,
    )
    num_episodes = default_num_episodes(dataset_name) if num_episodes is None else num_episodes
    num_val = max(1, num_episodes // 10) if num_val_episodes is None else num_val_episodes
    if num_episodes < 1 or num_val < 1:
        raise ValueError(
            f"need at least one train and one val episode, got {num_episodes}, {num_val}"
        )
    if isinstance(num_workers, bool) or not isinstance(num_workers, int) or num_workers < 1:
        raise ValueError(f"num_workers must be an integer >= 1, got {num_workers!r}")
    out_path = Path(out_path)
    if out_path.suffix != ".npz":
        raise ValueError(f"out_path must end in .npz, got {out_path}")
    val_path = out_path.with_name(out_path.name.replace(".npz", "-val.npz"))
    for path in (out_path, val_path):
        if path.is_dir():
            raise ValueError(f"{path} is a directory; out_path must name an .npz file")
    out_path.parent.mkdir(parents=True, exist_ok=True)  # fails now, not after generating
    seeds = [int(s) for s in np.random.SeedSequence(seed).generate_state(num_episodes + num_val)]
    logger.info("generating %s: %d + %d episodes of %d steps, %d worker(s)",
                dataset_name, num_episodes, num_val, config.max_episode_steps, num_workers)  # fmt: skip
    episodes = list(
        tqdm(
            _episodes(config, seeds, num_workers),
            total=len(seeds),
            desc=dataset_name,
            unit="episode",
            disable=not progress,
        )
    )
    # val first: a complete train file then implies a complete val file.
    save_npz_atomic(val_path, _concat(episodes[num_episodes:]))
    save_npz_atomic(out_path, _concat(episodes[:num_episodes]))
    logger.info("wrote %s and %s", out_path, val_path)
    return out_path, val_path
