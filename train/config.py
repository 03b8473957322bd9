"""What a training run depends on: ``TrainConfig`` and the model's ``ModelConfig``.

Each option field is declared once, with its help text, bounds and choices
(:func:`.options.option`): the ``train`` commands' options are built from these fields, and
recipes (``recipes/*.toml``) and ``--set key=value`` are checked against them. This module
imports neither torch nor NumPy, so ``monobev-data train stage1 --help`` reads it for free.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

from monobev_data.pipeline.defaults import DEFAULT_IO_TIMEOUT_S, IO_TIMEOUT_HELP

from .options import ALL_STAGES, check_fields, option, options, read_recipe, recipe_keys, recipe_path

# Feature width D of each supported BR-1 backbone (after global average pooling).
BACKBONES = {"resnet18": 512, "resnet34": 512, "resnet50": 2048, "resnet101": 2048, "resnet152": 2048}

# What BR-4 sees, by name. The paper only says BR-4 combines "the estimated bird's-eye view
# map and the deep representation", so every reading is a named, switchable choice. Parts:
#   feat: BR-1 feature (D)   enc: BR-2 front-box encoding (256)
#   top:  BR-3 top-box estimate (4)   box: the raw normalised front box (4)
BR3_INPUTS: dict[str, tuple[str, ...]] = {"feat+enc": ("feat", "enc"), "enc": ("enc",)}
BR4_INPUTS: dict[str, tuple[str, ...]] = {
    "feat+top": ("feat", "enc", "top"),  # default: BR-3's own input plus BR-3's estimate
    "feat": ("feat",),  # appearance only: BR-4 ignores both box branches
    "feat+enc": ("feat", "enc"),  # BR-3's input, without its bird's-eye estimate
    "feat+top+box": ("feat", "enc", "top", "box"),  # default plus the raw front box
}
POSITIONS = ("br4", "fit2d", "br3")
DEPTH_FORMS = ("linear", "log", "box_height")
YAW_TARGETS = ("alpha", "rotation_y")
OPTIMIZERS = ("sgd", "adamw")
SCHEDULES = ("step", "cosine")
BR3_HELP = ("What BR-3 sees: feat+enc (the paper's: BR-1's feature and BR-2's encoding of the front box) or enc "
            "(BR-2's encoding alone).")
TOP_HIDDEN_HELP = "BR-3 hidden width."
TOP_LAYERS_HELP = "BR-3 depth incl. the 4-d output layer (paper: 8)."
POSITION_HELP = ("Where a KITTI object's location comes from: br4 (BR-4's X, Y, Z), fit2d (the 3D box of BR-4's "
                 "size and yaw fitted to the 2D box, Deep3DBox) or br3 (x and z the centre of BR-3's bird's-eye box, "
                 "y BR-4's).")


@dataclass
class ModelConfig:
    """Architecture and loss choices. Defaults follow the paper where it is specific."""

    # BR-1; resnet18 for CPU work and tests. TrainConfig.backbone sets it for a run.
    backbone: str = option("resnet50", "BR-1.", choices=BACKBONES, stages=(), settable=False)
    box_hidden: int = option(256, "BR-2 width: all its FC layers, so its encoding (paper: 256).", min=1, stages=())
    box_layers: int = option(4, "BR-2 depth (paper: 4).", min=1, stages=())
    # paper: 8 layers, width unstated. TrainConfig.top_hidden/top_layers (a recipe's: 256 x 4 in
    # learn, 1024 x 8 in paper) set them for a run.
    top_hidden: int = option(1024, TOP_HIDDEN_HELP, min=1, stages=(), settable=False)
    top_layers: int = option(8, TOP_LAYERS_HELP, min=1, stages=(), settable=False)
    target_hidden: int = option(1024, "BR-4 hidden width.", min=1, stages=())
    target_layers: int = option(8, "BR-4 depth incl. the 8-d output layer (paper: 8).", min=1, stages=())
    # after every FC layer but a head's output layer (paper: 0.25); TrainConfig.dropout sets it for a run
    dropout: float = option(0.25, "Dropout.", stages=(), settable=False)
    # "feat+enc" is the paper's concat(BR-1 feature, BR-2 encoding); "enc" is the front box
    # alone. TrainConfig.br3_input (a recipe's: enc in learn, feat+enc in paper) sets it for a run.
    br3_input: str = option("feat+enc", BR3_HELP, choices=BR3_INPUTS, stages=(), settable=False)
    br4_input: str = option("feat+top", "What BR-4 sees (train/config.py, BR4_INPUTS).", choices=BR4_INPUTS,
                            stages=(2,))
    depth_loss_weight: float = option(0.1, "Weight of the depth-aware term of the stage-2 loss (0: off).", min=0.0,
                                      stages=(2,))
    # "rotation_y" is the paper's; "alpha" (the observation angle, what a crop shows) is
    # converted back with BR-4's own position: ry = alpha + atan2(x, z). The two are within a
    # fraction of a degree (docs/training-results.md); rotation_y stays the default.
    yaw: str = option("rotation_y", "What BR-4's sin/cos regress: rotation_y (paper) or alpha (converted with "
                      "BR-4's own position).", choices=YAW_TARGETS, stages=(2,))
    # What BR-4's Z output regresses (train/model.py, encode_depth): Eq. 1's (z - 50) / 50 weighs
    # an error in metres alike near and far and leaves the 1 / (box height) law for the MLP to
    # learn; log and box_height are scale-aware (an error is a ratio), box_height hands BR-4 the
    # pinhole depth f H / h and leaves it the correction (perspective, truncation).
    depth_form: str = option("linear", "What BR-4's Z regresses: linear (Eq. 1, paper), log ((ln z - ln 20) / ln 5) "
                             "or box_height (2 ln(z h / (f H)): z from the 2D box height h, BR-4's H and the focal "
                             "length f, corrected by BR-4).", choices=DEPTH_FORMS, stages=(2,))
    # fit2d is the translation that makes the 3D box of BR-4's dimensions and yaw fit the 2D
    # box (pipeline/geometry/fit.py; objects cut by the image edge keep BR-4's); br3 reads x and z
    # off BR-3's top box. Not trained: predict/eval --position overrides it. TrainConfig.position
    # (a recipe's: br3 in learn, br4 in paper) sets it for a run.
    position: str = option("br4", POSITION_HELP + " Saved for predict/eval.", choices=POSITIONS, stages=(),
                           settable=False)

    @classmethod
    def from_saved(cls, saved: dict) -> ModelConfig:
        """The config of a checkpoint; one saved before ``yaw`` existed regressed rotation_y."""
        return cls(**{"yaw": "rotation_y", **saved})

    def __post_init__(self):
        check_fields(self)
        if not 0.0 <= self.dropout < 1.0:
            raise ValueError(f"dropout must be in [0, 1), got {self.dropout}")

    @property
    def feature_dim(self) -> int:
        """D, the BR-1 feature width."""
        return BACKBONES[self.backbone]

    @property
    def br3_in_dim(self) -> int:
        """Width of BR-3's input vector for ``br3_input``."""
        return sum({"feat": self.feature_dim, "enc": self.box_hidden}[p] for p in BR3_INPUTS[self.br3_input])

    @property
    def br4_in_dim(self) -> int:
        """Width of BR-4's input vector for ``br4_input``."""
        width = {"feat": self.feature_dim, "enc": self.box_hidden, "top": 4, "box": 4}
        return sum(width[p] for p in BR4_INPUTS[self.br4_input])


@dataclass
class TrainConfig:
    """Everything a run depends on; saved as ``RUN_DIR/config.json`` and in every checkpoint.

    Fields declared ``recipe=True`` left None take the value of the run's recipe
    (``recipes/<recipe>.toml``, or a .toml file)."""

    stage: int = 1  # 0: BR-1 pretraining (backbone.py); 1: BR-2 + BR-3 on top boxes; 2: BR-4 (needs init)
    recipe: str = option("learn", "The values of the options left unset whose default is the recipe's: learn "
                         "(what learns here), paper (the paper's) or a .toml file (docs/training.md, Recipes).",
                         settable=False)
    data: list[str] = option(factory=list, help="Shard dataset URL to train on (repeatable; folder, file://, s3://).",
                             required=ALL_STAGES)
    split: str | None = option(None, "Manifest split to use (default: all).")
    # empty: best.pt by train loss
    val_data: list[str] = option(factory=list, help="Validation shard dataset URL (repeatable).")
    val_split: str | None = option(None, "Manifest split of --val-data (default: all).")
    out: str = option("runs/train", "RUN_DIR: checkpoints, metrics, loss curves, feature cache.", path="dir",
                      required=ALL_STAGES)
    epochs: int | None = option(None, "Epochs.", min=1, recipe=True)
    # paper: unstated; 64 is a common V100 choice
    batch_size: int = option(64, "Batch size per rank.", min=1)
    optimizer: str | None = option(None, "Optimiser.", choices=OPTIMIZERS, recipe=True)
    lr: float | None = option(None, "Learning rate.", min=1e-12, recipe=True)
    schedule: str | None = option(None, "lr schedule: step (the lr times lr_gamma every --lr-step epochs) or cosine "
                                  "(to 0 over the epochs).", choices=SCHEDULES, recipe=True)
    lr_step: int | None = option(None, "Epochs between steps of the step schedule.", min=1, recipe=True)
    lr_gamma: float = option(0.1, "Factor of the lr at each step of the step schedule (paper: 0.1).", min=0.0,
                               stages=())
    momentum: float = option(0.9, "SGD momentum (paper: 0.9).", min=0.0, max=0.999)
    weight_decay: float | None = option(None, "Weight decay.", min=0.0, recipe=True)
    # deep tanh heads can blow up at lr 0.01
    grad_clip: float | None = option(None, "Max global gradient norm (0: off).", min=0.0, recipe=True)
    # overrides model.position; a stage-2 choice that every stage's config carries (recipes set
    # each key for every stage)
    position: str | None = option(None, POSITION_HELP + " Saved in the checkpoint for predict/eval.",
                                  choices=POSITIONS, recipe=True, stages=(2,))
    # overrides model.br3_input; the front box alone places the top box better than with BR-1's
    # feature here (docs/training-results.md, "Top-view boxes at IoU 0.75")
    br3_input: str | None = option(None, BR3_HELP + " Stage 2 and a fine-tune take --init's.", choices=BR3_INPUTS,
                                   recipe=True, stages=(1,))
    # override model.top_hidden/top_layers; 256 x 4 (learn) places the top box better at IoU 0.75
    # and trains faster than 1024 x 8 (docs/training-results.md, "Top-view boxes at IoU 0.75")
    top_hidden: int | None = option(None, TOP_HIDDEN_HELP + " Stage 2 and a fine-tune take --init's.", min=1,
                                    recipe=True, stages=())
    top_layers: int | None = option(None, TOP_LAYERS_HELP + " Stage 2 and a fine-tune take --init's.", min=1,
                                    recipe=True, stages=())
    # overrides model.dropout
    dropout: float | None = option(None, "Dropout after every FC layer of BR-2..BR-4.", min=0.0, max=0.95,
                                   recipe=True, stages=(1, 2))
    backbone: str | None = option(None, "BR-1 (default: read from --backbone-weights, else resnet18 in train "
                                  "backbone, resnet50 in stage 1).", choices=BACKBONES, stages=(0, 1))
    backbone_weights: str | None = option(None, "Local torchvision ResNet state dict: ImageNet's, or a `train "
                                          "backbone` RUN_DIR/backbone.pt (none: random init, warned).", path="file",
                                          stages=(0, 1))
    # crops are stored at 224 and resized; stage 2 takes --init's
    image_size: int = option(224, "BR-1 input side in px (crops are 224; smaller is faster on CPU). Use the "
                             "backbone's.", min=32, max=1024, stages=(0, 1))
    init: str | None = option(None, "A stage-1 checkpoint: stage 2 starts from its BR-1..BR-3, stage 1 fine-tunes "
                              "it (e.g. SAV's, into KITTI's top-view frame). Its BR-1, architecture and image "
                              "size win.", path="file", stages=(1, 2), required=(2,))
    cache_features: bool | None = option(None, "Cache BR-1 features once under RUN_DIR/features and train the heads "
                                         "on them.", recipe=True, stages=(1, 2))
    views: int = option(1, "Cached views per crop (view 0 un-augmented; epoch e uses view e % N).", min=1,
                        stages=(1, 2))
    # the statistics come from the training cache, are saved in the checkpoint and applied at
    # predict time. Off in both recipes: on a pretrained BR-1 it amplified the unused feature
    # dimensions (docs/training-results.md).
    standardize_features: bool | None = option(None, "With the feature cache: standardise features per "
                                               "dimension.", recipe=True, stages=(1,))
    augment: bool | None = option(None, "The paper's augmentation: flip, brightness, contrast, hue/saturation, "
                                  "noise, each with probability augment_p.", recipe=True)
    augment_p: float = option(0.25, "Probability of each augmentation (paper: 0.25).", min=0.0, max=1.0,
                              stages=())
    shuffle_buffer: int = option(1000, "Block size of the stream's shuffle.", min=1, stages=())
    # open_dataset's cache_dir, cache_limit and prefetch_bytes
    cache_dir: str | None = option(None, "Keep verified shards of --data/--val-data on local disk here (shared by "
                                   "the node's workers and ranks): epoch 2 and --resume read no object storage.",
                                   path="dir")
    cache_limit: int | None = option(None, "Bytes --cache-dir may hold, least recently used evicted (default: "
                                     "16 GiB).", min=1)
    prefetch_bytes: int | None = option(None, "Per stream, bytes of shards fetched ahead (default: 64 MiB from "
                                        "object stores, 0 from local folders).", min=0)
    # the commands' default is the CPU cores (pipeline/cli/common.py, default_loader_workers)
    workers: int = option(0, "DataLoader worker processes per rank (default: the CPU cores, shared among "
                          "torchrun's ranks; 0: load in the training process).", min=0)
    seed: int = option(0, "Seed of every random choice.")
    resume: bool = option(False, "Continue from RUN_DIR/last.pt (at its epoch and step).", flag=True)
    max_steps: int = option(0, "Stop (and save last.pt) after this many steps in all (0: no limit).", min=0)
    save_every: int = option(0, "Also save last.pt every N steps, for a mid-epoch resume (0: epoch ends only).",
                             min=0, stages=())
    save_epochs: int = option(0, "Epochs between epoch-end saves of last.pt/best.pt (0: about 20 per run).", min=0,
                             stages=())
    device: str = option("auto", "auto|cpu|cuda (auto: cuda if available).")
    io_timeout: float = option(DEFAULT_IO_TIMEOUT_S, IO_TIMEOUT_HELP, min=0.1)
    version: int | None = option(None, "Dataset version of every --data to read (default: the current one; "
                                 "--resume: the one it started on).", min=0)
    val_version: int | None = option(None, "Dataset version of every --val-data to read (default: as --version).",
                                     min=0)
    keep_checkpoints: int = option(2, "2: best.pt (weights) and last.pt (resume state); 1: best.pt only (last.pt "
                                   "removed when the run ends; stage 0: backbone.pt).", min=1, max=2)
    progress: bool = option(True, "Step progress on stderr (a bar on a terminal, a line every 10 s in a log); "
                            "-q turns it off.", stages=())
    log_epochs: int = option(1, "Print an epoch line every N epochs (and the last); metrics.jsonl has every epoch.",
                             min=1, stages=())
    # Filled by the trainer, not options: what the run read ({"train": [...], "val": [...]} of
    # provenance.data_records) and the top-view frame BR-3 learned in (stage 2: its --init's)
    datasets: dict = field(default_factory=dict)
    top_frame: str | None = None
    model: ModelConfig = field(default_factory=ModelConfig)

    def __post_init__(self):
        if isinstance(self.model, dict):
            for k in RUN_MODEL_KEYS:  # left unset (saved before it was a run option): the model's
                if getattr(self, k) is None and k in self.model:
                    setattr(self, k, self.model[k])
            self.model = ModelConfig.from_saved(self.model)
        self.data, self.val_data = [str(u) for u in self.data], [str(u) for u in self.val_data]
        if self.stage not in (0, 1, 2):
            raise ValueError(f"stage must be 0, 1 or 2, got {self.stage}")
        recipe_path(self.recipe)  # an unknown name is refused even when every value is given
        filled = [k for k in recipe_keys(TrainConfig) if getattr(self, k) is None]
        if filled:  # a resolved config (config.json, a checkpoint) reads no recipe file again
            values = read_recipe(self.recipe, TrainConfig)[self.stage]
            for k in filled:
                setattr(self, k, values[k])
        if "standardize_features" in filled and not self.cache_features:
            self.standardize_features = False  # the recipe's choice needs the cache's statistics
        check_fields(self)
        if self.stage == 0 and self.cache_features:
            raise ValueError("stage 0 trains BR-1 itself: its features cannot be cached (cache_features=False)")
        if self.backbone is None:
            if self.backbone_weights:
                from .model import backbone_of_file  # reads the weights file: torch

                self.backbone = backbone_of_file(self.backbone_weights)
            else:
                self.backbone = "resnet18" if self.stage == 0 else "resnet50"
        if not self.data:
            raise ValueError("no training data: give at least one --data URL")
        if self.stage == 2 and not self.init:
            raise ValueError("stage 2 needs --init CHECKPOINT (a stage-1 checkpoint)")
        if self.stage == 0 and self.init:
            raise ValueError("stage 0 takes no --init (continue BR-1 from a file with --backbone-weights)")
        if self.standardize_features and not self.cache_features:
            raise ValueError("standardize_features needs cache_features (its statistics come from the cache)")
        self.model = dataclasses.replace(self.model, **{k: getattr(self, k) for k in RUN_MODEL_KEYS})

    @property
    def every_epochs(self) -> int:
        """Epochs between epoch-end checkpoints (``save_epochs``, or ~20 per run)."""
        return self.save_epochs or max(1, self.epochs // 20)


# The ModelConfig fields a run sets: TrainConfig's option of the same name overrides the model's
# (backbone, dropout, position, br3_input, top_hidden, top_layers).
RUN_MODEL_KEYS = tuple(k for k in options(TrainConfig) if k in options(ModelConfig))
# BR-3's architecture among them: stage 2 and a fine-tune take --init's, --resume last.pt's.
BR3_KEYS = ("br3_input", "top_hidden", "top_layers")
assert set(BR3_KEYS) <= set(RUN_MODEL_KEYS)
