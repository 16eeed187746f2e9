"""An engine-level model: one goal-conditioned policy for every pipe of an engine, and its identity.

A model directory holds the policy (``model.pt`` / ``model.json``, an `agent.Checkpoint` whose
task is ``ENGINE_TASK``; ``policy.npz``, its actor as numpy arrays, so that routing with the model
loads no torch: `policy`), ``engine.json`` (what it was pretrained on and how well it did on
held-out random tasks) and ``tables/`` (the scene's potential tables, so a new process does not
rebuild them). The model is bound to its engine: the scene name, the layout space, the rules and
the table cell size must match exactly, or the model is refused with a message that says what
differs and how to fix it. Obstacles may differ: that is a design change, which the policy sees
through its rays and which a short fine-tune adapts it to (``stale_for`` tells).
"""
from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from slpr_planner.rl.agent import Checkpoint, CheckpointError, checkpoint_metadata
from slpr_planner.rl.batched_env import StateScales
from slpr_planner.rl.config import AgentConfig
from slpr_planner.rl.policy import GaussianPolicy

ENGINE_FILE = "engine.json"
TABLES_DIR = "tables"
ENGINE_TASK = "*engine*"
FORMAT = 1


def _sha256(text: str) -> str:
    return hashlib.sha256(text.encode()).hexdigest()


def engine_signature(environment) -> dict[str, str]:
    """What binds a model to its engine: scene name, layout space, rules and table cell size."""
    scene = environment.scene
    return {"scene": scene.name,
            "layout_sha256": _sha256(scene.layout.model_dump_json()),
            "rules_sha256": _sha256(json.dumps([r.model_dump(mode="json") for r in scene.rules],
                                               sort_keys=True)),
            "cell_size": "per-diameter" if environment.cell_size is None else f"{environment.cell_size:g}"}


def obstacles_sha256(environment) -> str:
    """The environment's obstacles (ids and meshes, to 0.01 mm): what a design change alters."""
    digest = hashlib.sha256()
    for obstacle_id, mesh in sorted(environment.obstacle_meshes().items()):
        digest.update(obstacle_id.encode())
        digest.update(np.round(np.asarray(mesh.vertices, float), 2).tobytes())
        digest.update(np.asarray(mesh.faces, np.int64).tobytes())
    return digest.hexdigest()


_WHAT = {"scene": "scene name", "layout_sha256": "layout space (casing, nacelle, z range)",
         "rules_sha256": "rules", "cell_size": "table cell size"}


@dataclass
class EngineModel:
    """A pretrained engine policy with its metadata (see the module docstring).

    heldout: the held-out evaluations during pretraining, each {"time_s", "episodes",
    "solved": fraction of held-out random tasks with a clean arrival among the rollouts}; the
    saved policy is the best of them (``chosen``), not the last. A loaded model reads its
    checkpoint's tensors (torch) only when something trains from it (`checkpoint`).
    """

    policy: GaussianPolicy
    config: AgentConfig
    scales: StateScales
    episodes: int
    signature: dict[str, str]
    obstacles_sha256: str
    environment_version: int
    diameters: list[float]
    pretrain: dict = field(default_factory=dict)
    heldout: list[dict] = field(default_factory=list)
    chosen: int = -1
    source: Path | None = None  # the directory it was loaded from
    trained: Checkpoint | None = field(default=None, repr=False)  # its checkpoint, once read

    @classmethod
    def of(cls, checkpoint: Checkpoint, signature: dict[str, str], obstacles: str, environment_version: int,
           diameters: list[float], pretrain: dict, heldout: list[dict], chosen: int) -> EngineModel:
        """The model of a pretraining's checkpoint."""
        return cls(GaussianPolicy.from_actor_state(checkpoint.ppo_state["actor"]), checkpoint.config,
                   checkpoint.scales, checkpoint.episodes, signature, obstacles, environment_version,
                   diameters, pretrain, heldout, chosen, trained=checkpoint)

    @property
    def checkpoint(self) -> Checkpoint:
        """The full checkpoint (networks and optimizers: what a fine-tune starts from); imports torch."""
        if self.trained is None:
            self.trained = Checkpoint.load(self.source)
        return self.trained

    def check_compatible(self, environment, source: str | Path = "the engine model") -> None:
        """Raise CheckpointError naming what differs when the model was pretrained for another
        engine (scene, layout space, rules or cell size)."""
        mine, theirs = self.signature, engine_signature(environment)
        differs = [key for key in _WHAT if mine.get(key) != theirs.get(key)]
        if differs:
            what = ", ".join(_WHAT[key] for key in differs)
            raise CheckpointError(
                f"{source}: pretrained for scene '{mine.get('scene')}', not for this one "
                f"('{theirs['scene']}'): the {what} differ; pretrain a model for this scene "
                f"with `slpr pretrain --scene FILE --out DIR`")

    def stale_for(self, environment) -> bool:
        """The obstacles differ from those it was pretrained on (a design change since)."""
        return obstacles_sha256(environment) != self.obstacles_sha256

    def save(self, directory: str | Path, environment=None) -> Path:
        """Write the model (and, given the environment, its tables) into directory."""
        directory = Path(directory)
        self.checkpoint.save(directory)
        self.policy.save(directory)
        meta = {"format": FORMAT, "signature": self.signature,
                "obstacles_sha256": self.obstacles_sha256,
                "environment_version": self.environment_version, "diameters": self.diameters,
                "pretrain": self.pretrain, "heldout": self.heldout, "chosen": self.chosen}
        tmp = directory / (ENGINE_FILE + ".tmp")
        tmp.write_text(json.dumps(meta, indent=2) + "\n")
        tmp.replace(directory / ENGINE_FILE)
        if environment is not None:
            self.save_tables(directory, environment)
        return directory

    def save_tables(self, directory: str | Path, environment) -> list[Path]:
        """Write the environment's tables of the model's diameters into directory's tables, and
        delete every other table file there: a file of another key (an older slpr_env_server, a
        changed scene) is never read again. -> the files written."""
        tables = Path(directory) / TABLES_DIR
        for diameter in self.diameters:
            environment.table(diameter)
        written = environment.save_tables(tables)
        for stale in set(tables.glob("table-*.npz")) - set(written):
            stale.unlink()
        return written

    @classmethod
    def load(cls, directory: str | Path) -> "EngineModel":
        """Read a directory written by ``save``; CheckpointError if it is not an engine model."""
        directory = Path(directory)
        path = directory / ENGINE_FILE
        if not path.is_file():
            raise CheckpointError(f"{directory}: no {ENGINE_FILE} here; pass a directory written "
                                  f"by `slpr pretrain --out DIR`")
        try:
            meta = json.loads(path.read_text())
            if meta.get("format") != FORMAT:
                raise CheckpointError(f"{path}: engine model format {meta.get('format')}, this "
                                      f"version reads {FORMAT}; pretrain it again")
            checkpoint = None
            policy = GaussianPolicy.load(directory)
            if policy is None:  # a model saved before policy.npz: its actor comes from the tensors
                checkpoint = Checkpoint.load(directory)
                policy = GaussianPolicy.from_actor_state(checkpoint.ppo_state["actor"])
            info = checkpoint_metadata(directory)
            return cls(policy, info.config, info.scales, info.episodes, dict(meta["signature"]),
                       str(meta["obstacles_sha256"]), int(meta["environment_version"]),
                       [float(d) for d in meta["diameters"]], dict(meta.get("pretrain", {})),
                       list(meta.get("heldout", [])), int(meta.get("chosen", -1)), directory, checkpoint)
        except (KeyError, TypeError, ValueError) as error:
            if isinstance(error, CheckpointError):
                raise
            raise CheckpointError(f"{path}: not a readable engine model ({error})") from error

    def load_tables(self, directory: str | Path, environment) -> int:
        """Load the cached tables of directory into environment (only those that match it
        exactly); the number loaded."""
        tables = Path(directory) / TABLES_DIR
        return environment.load_tables(tables) if tables.is_dir() else 0

    def summary(self) -> dict:
        """What `slpr pretrain` prints and the planner logs."""
        best = self.heldout[self.chosen] if self.heldout and self.chosen >= 0 else {}
        return {"scene": self.signature.get("scene"), "diameters": self.diameters,
                "episodes": self.episodes, "heldout_solved": best.get("solved"),
                "pretrain": self.pretrain}
