"""The generalist: one network for any hand motion, trained on windows simulated on the fly.

Data: every batch is simulated when it is needed (:class:`maghand.sim.variation.ClipSimulator`:
short clips of the ``general`` motion, each with its own hand and device), so
no window is seen twice and nothing can be memorised. Batch ``i`` of worker
``w`` is drawn from the seed ``[seed, w, i]``: the stream is reproducible, a
resumed run continues where it stopped (the restored epoch fixes the next
batch index) and each worker of a multi-machine run simulates its own share.
The pipeline is ``tf.data`` (``range`` -> parallel ``numpy_function`` ->
``prefetch``); the validation set is fixed, from its own seed, same distribution.

Network (``model.architecture``):
- ``paper``: the paper's input (Eq. 1 standardization) and CNN;
- ``scale_free``: each marker's coil pattern divided by its RMS, plus the
  log RMS (:class:`maghand.net.layers.MarkerNormalize`); the same CNN on the
  current frame's patterns, the earlier frames' patterns and all log scales
  into the dense layers.
Both share one trunk between two heads: palm (position in Eq. 2 units and
the 6-D rotation, continuous over every yaw) and fingers (Eq. 2 units),
trained together with MAE. They are saved as ``palm.keras`` (position m and
unit quaternion) and ``fingers.keras`` (degrees), the same contract as the
paper run, so the export and every downstream tool take them unchanged.
"""

from __future__ import annotations

import json
import logging
import time
from dataclasses import dataclass
from pathlib import Path

import keras
import numpy as np
import pandas as pd
from scipy.spatial.transform import Rotation

from maghand import metrics, report
from maghand.io.outputs import write_text_atomically
from maghand.layout import N_COILS
from maghand.net.layers import (
    CoilGrid,
    Denormalize,
    MarkerGrids,
    MarkerNormalize,
    PalmOutput,
    SplitHistory,
    Standardize,
)
from maghand.net.model import conv_features
from maghand.net.training import drop_backup, fit_verbosity, make_optimizer, save_keras
from maghand.pose import FINGER_SLICE, PALM_POSITION_SLICE, PALM_QUATERNION_SLICE
from maghand.forward.hand import HandModel
from maghand.sim.motion import GeneralMotion
from maghand.sim.sessions import simulator_from_config
from maghand.sim.variation import ClipSimulator, Variation

log = logging.getLogger(__name__)

ARCHITECTURES = ("paper", "scale_free", "per_marker")


@dataclass(frozen=True)
class TargetScaling:
    """Fixed Eq. 2 ranges of the generalist's targets (from the protocol, not from data).

    Attributes:
        position_low, position_high: (3,) palm position range, m.
        finger_low, finger_high: (25,) finger angle range, degrees (the joint limits).
    """

    position_low: np.ndarray
    position_high: np.ndarray
    finger_low: np.ndarray
    finger_high: np.ndarray

    @classmethod
    def for_motion(cls, motion: GeneralMotion = GeneralMotion(), hand: HandModel = HandModel()) -> "TargetScaling":
        low = np.array([motion.x_range[0], motion.y_range[0], 0.0])
        high = np.array([motion.x_range[1], motion.y_range[1], motion.z_range[1] + 0.05])
        return cls(low, high, hand.joint_limits_deg[:, 0].copy(), hand.joint_limits_deg[:, 1].copy())

    def encode(self, pose: np.ndarray) -> dict[str, np.ndarray]:
        """Pose vectors (N, 32) -> {"palm": (N, 9), "fingers": (N, 25)} float32 network targets."""
        position = 2 * (pose[:, PALM_POSITION_SLICE] - self.position_low) / (self.position_high - self.position_low) - 1
        matrix = Rotation.from_quat(pose[:, PALM_QUATERNION_SLICE]).as_matrix()
        sixd = np.concatenate([matrix[:, :, 0], matrix[:, :, 1]], axis=1)
        fingers = 2 * (pose[:, FINGER_SLICE] - self.finger_low) / (self.finger_high - self.finger_low) - 1
        return {
            "palm": np.concatenate([position, sixd], axis=1).astype(np.float32),
            "fingers": fingers.astype(np.float32),
        }

    def decode(self, palm: np.ndarray, fingers: np.ndarray) -> np.ndarray:
        """Network outputs {"palm": (N, 9), "fingers": (N, 25)} -> pose vectors (N, 32) (NumPy reference)."""
        position = (palm[:, :3] + 1) * 0.5 * (self.position_high - self.position_low) + self.position_low
        a, b = palm[:, 3:6], palm[:, 6:9]
        x = a / np.linalg.norm(a, axis=1, keepdims=True)
        y = b - np.sum(x * b, axis=1, keepdims=True) * x
        y /= np.linalg.norm(y, axis=1, keepdims=True)
        quat = Rotation.from_matrix(np.stack([x, y, np.cross(x, y)], axis=2)).as_quat()
        quat = np.where(quat[:, 3:4] < 0, -quat, quat)
        angles = (fingers + 1) * 0.5 * (self.finger_high - self.finger_low) + self.finger_low
        return np.concatenate([position, quat, angles], axis=1)


def clip_simulator(config: dict) -> ClipSimulator:
    """The configured stream source: nominal simulator, variation ranges, history."""
    return ClipSimulator(
        simulator_from_config(config), Variation.from_dict(config["variation"]), config["preprocess"]["history"]
    )


def validation_set(source: ClipSimulator, config: dict) -> tuple[np.ndarray, np.ndarray]:
    """The fixed validation windows and exact poses, from the stream's distribution and their own seed."""
    stream = config["stream"]
    rng = np.random.default_rng([config["training"]["seed"], 1_000_003])
    return source.clips(rng, stream["validation_clips"], stream["windows_per_clip"])


def window_dataset(
    source: ClipSimulator,
    scaling: TargetScaling,
    config: dict,
    start_batch: int,
    n_batches: int,
    shard: int = 0,
    recorded: tuple[np.ndarray, np.ndarray] | None = None,
):
    """tf.data stream of (windows, targets) batches ``start_batch`` ... ``start_batch + n_batches - 1``.

    Batch ``i`` is simulated from the seed ``[training.seed, shard, i]`` by
    ``stream.parallel_calls`` parallel calls; order is kept (deterministic).
    With ``recorded`` (windows (K, history + 1, M, 32) V and their poses (K, 32), maghand.live.labels), the last
    ``training.recorded_fraction`` of every batch are recorded windows drawn with the batch's own seed: the
    mix is as reproducible and resumable as the stream.
    """
    import tensorflow as tf

    stream, seed = config["stream"], int(config["training"]["seed"])
    clips, per_clip = stream["clips_per_batch"], stream["windows_per_clip"]
    n = clips * per_clip
    m = source.simulator.n_markers
    frames = config["preprocess"]["history"] + 1

    n_recorded = int(round(float(config["training"].get("recorded_fraction") or 0.0) * n)) if recorded else 0

    def make(index):
        rng = np.random.default_rng([seed, shard, int(index)])
        x, pose = source.clips(rng, clips, per_clip)
        if n_recorded and recorded is not None:  # the unit's own windows in place of the batch's last simulated ones
            pick = rng.integers(0, len(recorded[0]), n_recorded)
            x[n - n_recorded :], pose[n - n_recorded :] = recorded[0][pick], recorded[1][pick]
        y = scaling.encode(pose)
        return x, y["palm"], y["fingers"]

    def simulate(index):
        x, palm, fingers = tf.numpy_function(make, [index], (tf.float32, tf.float32, tf.float32), stateful=False)
        x.set_shape((n, frames, m, N_COILS))
        palm.set_shape((n, 9))
        fingers.set_shape((n, 25))
        return x, {"palm": palm, "fingers": fingers}

    data = tf.data.Dataset.range(start_batch, start_batch + n_batches)
    data = data.map(simulate, num_parallel_calls=int(stream["parallel_calls"]), deterministic=True)
    options = tf.data.Options()
    # Each worker simulates its own share (its shard's seeds); Keras must not shard the stream again.
    options.experimental_distribute.auto_shard_policy = tf.data.experimental.AutoShardPolicy.OFF
    return data.prefetch(int(stream["prefetch"])).with_options(options)


def build_general_network(model_cfg: dict, n_markers: int, history: int) -> keras.Model:
    """Trainable network: raw windows (B, history+1, M, 32) V -> {"palm": (B, 9), "fingers": (B, 25)} normalized."""
    window = keras.Input(shape=(history + 1, n_markers, N_COILS), name="voltages")
    architecture = model_cfg["architecture"]
    if architecture == "paper":
        standardized = Standardize(n_markers, name="standardize")(window)
        current, past = SplitHistory(name="split_history")(standardized)
        features = conv_features(model_cfg, n_markers, "general")(CoilGrid(name="coil_grid")(current))
        x = keras.layers.Concatenate(name="features_and_history")([features, past])
    elif architecture == "per_marker":
        pattern, scale = MarkerNormalize(n_markers, name="marker_normalize")(window)
        current, past = SplitHistory(name="split_history")(pattern)
        grids = MarkerGrids(name="marker_grids")(current)  # (B, M, 6, 6, 1)
        encoder = _marker_encoder(model_cfg)
        features = keras.layers.Flatten(name="marker_features")(
            keras.layers.TimeDistributed(encoder, name="per_marker_cnn")(grids)
        )
        scales = keras.layers.Flatten(name="log_scales")(scale)
        x = keras.layers.Concatenate(name="features_and_history")([features, past, scales])
    elif architecture == "scale_free":
        pattern, scale = MarkerNormalize(n_markers, name="marker_normalize")(window)
        current, past = SplitHistory(name="split_history")(pattern)
        features = conv_features(model_cfg, n_markers, "general")(CoilGrid(name="coil_grid")(current))
        scales = keras.layers.Flatten(name="log_scales")(scale)
        x = keras.layers.Concatenate(name="features_and_history")([features, past, scales])
    else:
        raise ValueError(f"unknown architecture {architecture!r}; expected one of {ARCHITECTURES}")
    for k, units in enumerate(model_cfg["dense_units"]):
        x = keras.layers.Dense(units, activation="relu", name=f"dense{k + 1}")(x)
    heads = {}
    for name, size in (("palm", 9), ("fingers", 25)):
        h = keras.layers.Dense(model_cfg["head_units"], activation="relu", name=f"{name}_hidden")(x)
        heads[name] = keras.layers.Dense(size, name=name)(h)
    return keras.Model(window, heads, name="general")


def _marker_encoder(model_cfg: dict) -> keras.Model:
    """The CNN shared by all markers: one marker's 6x6 coil pattern -> a feature vector."""
    grid = keras.Input(shape=(6, 6, 1), name="marker_grid")
    x = grid
    for k, filters in enumerate(model_cfg["marker_filters"]):
        x = keras.layers.Conv2D(filters, 3, padding="same", activation="relu", name=f"marker_conv{k + 1}")(x)
        if k == 1:
            x = keras.layers.AveragePooling2D(2, name="marker_pool")(x)
    x = keras.layers.Flatten(name="marker_flat")(x)
    x = keras.layers.Dense(model_cfg["marker_units"], activation="relu", name="marker_dense")(x)
    return keras.Model(grid, x, name="marker_encoder")


def set_input_statistics(network: keras.Model, windows: np.ndarray) -> None:
    """Fit the input layer's fixed statistics (Eq. 1 or the log-RMS scale) on ``windows`` (N, T, M, 32) V."""
    current = np.asarray(windows[:, -1], dtype=np.float64)
    names = [layer.name for layer in network.layers]
    if "standardize" in names:
        network.get_layer("standardize").set_statistics(current.mean(axis=0), np.maximum(current.std(axis=0), 1e-9))
    if "marker_normalize" in names:
        layer = network.get_layer("marker_normalize")
        log_rms = np.log(np.sqrt(np.mean(current**2, axis=-1) + layer.floor_v**2))
        layer.set_statistics(log_rms.mean(axis=0), np.maximum(log_rms.std(axis=0), 1e-3))


def load_run_weights(network: keras.Model, trained_models, source) -> None:
    """Copy a finished run's weights (its palm and fingers models, which share the trunk: ``trained_models``, as
    maghand.net.estimator.load gives them, verified) into ``network``, layer by layer by name, input statistics
    included; a layer the run lacks or shapes that differ are an error naming ``source``."""
    trained: dict[str, keras.layers.Layer] = {}
    for model in trained_models:
        for layer in model.layers:
            trained.setdefault(layer.name, layer)
    for layer in network.layers:
        if not layer.weights:
            continue
        if layer.name not in trained:
            raise ValueError(f"{source}: the run has no layer {layer.name!r} (another architecture?)")
        weights = trained[layer.name].get_weights()
        if [w.shape for w in weights] != [tuple(w.shape) for w in layer.weights]:
            raise ValueError(f"{source}: layer {layer.name!r} has weights of other shapes")
        layer.set_weights(weights)
    log.info("general: starting from the weights of %s", source)


def physical_models(network: keras.Model, scaling: TargetScaling) -> tuple[keras.Model, keras.Model]:
    """palm (B, 7: m, xyzw) and fingers (B, 25: degrees) models sharing the network's weights."""
    palm_out = PalmOutput(name="palm_output")
    palm = keras.Model(network.input, palm_out(network.output["palm"]), name="palm")
    palm_out.set_range(scaling.position_low, scaling.position_high)
    finger_out = Denormalize(25, name="denormalize")
    fingers = keras.Model(network.input, finger_out(network.output["fingers"]), name="fingers")
    finger_out.set_range(scaling.finger_low, scaling.finger_high)
    return palm, fingers


def score(pose_estimate: np.ndarray, pose_true: np.ndarray) -> dict[str, float]:
    """Median palm position error (m), palm rotation error (degrees) and finger angle error (degrees)."""
    return report.medians(metrics.per_frame_errors(pose_estimate, pose_true), report.HEADLINE)


class ValidationScores(keras.callbacks.Callback):
    """After each epoch: the validation medians in physical units and the simulated windows seen so far."""

    def __init__(self, x_val, pose_val, scaling: TargetScaling, windows_per_epoch: int, path: Path):
        super().__init__()
        self.x_val, self.pose_val, self.scaling = x_val, pose_val, scaling
        self.windows_per_epoch, self.path = windows_per_epoch, path
        self.started = time.monotonic()

    def on_epoch_end(self, epoch, logs=None):
        out = self.model.predict(self.x_val, batch_size=1024, verbose=0)
        scores = score(self.scaling.decode(out["palm"], out["fingers"]), self.pose_val)
        row = {
            "epoch": epoch,
            "windows_seen": (epoch + 1) * self.windows_per_epoch,
            **scores,
            "loss": (logs or {}).get("loss"),
            "val_loss": (logs or {}).get("val_loss"),
            "seconds": time.monotonic() - self.started,
        }
        append_history_row(self.path, row)
        log.info(
            "epoch %d: %s (validation medians)",
            epoch + 1,
            ", ".join(
                f"{report.MEASURES[k].name} {report.MEASURES[k].show(v)} {report.MEASURES[k].unit}"
                for k, v in scores.items()
            ),
        )


def append_history_row(path: Path, row: dict) -> None:
    """``row`` added to the history CSV at ``path``, the whole file rewritten under a temporary name and renamed
    into place: a reader (a dashboard, a test waiting for an epoch) never meets an empty or half-written file, and a
    run killed mid-write keeps the history it had."""
    old = pd.read_csv(path) if path.exists() else None
    frame = pd.DataFrame([row]) if old is None else pd.concat([old, pd.DataFrame([row])], ignore_index=True)
    write_text_atomically(path, frame.to_csv(index=False))


def restored_epoch(backup_dir: Path) -> int:
    """The (0-based) epoch a BackupAndRestore directory resumes at (0 if none).

    Keras 3 saves the index of the next epoch (``_current_epoch = epoch + 1`` at an epoch's end) and resumes
    there; adding one more skipped an epoch of the stream and left the resumed run a batch epoch short
    (tests/test_resume.py).
    """
    meta = backup_dir / "training_metadata.json"
    if not meta.exists():
        return 0
    return int(json.loads(meta.read_text()).get("epoch", 0))


def strategy_for(name: str, cpu_devices: int = 1):
    """The tf.distribute strategy named by the ``--strategy`` flag.

    ``mirrored`` replicates the model on this machine's GPUs, or, with
    ``cpu_devices`` > 1 and no GPU, on that many logical CPU devices (to test
    the distributed path on a laptop or in CI; it must run before TensorFlow
    has executed any op). ``multiworker`` spans the machines named by TF_CONFIG.
    """
    import tensorflow as tf

    if name == "default":
        return tf.distribute.get_strategy()
    if name == "mirrored":
        if cpu_devices > 1 and not tf.config.list_physical_devices("GPU"):
            cpu = tf.config.list_physical_devices("CPU")[0]
            tf.config.set_logical_device_configuration(cpu, [tf.config.LogicalDeviceConfiguration()] * cpu_devices)
            return tf.distribute.MirroredStrategy([f"/cpu:{k}" for k in range(cpu_devices)])
        return tf.distribute.MirroredStrategy()
    if name == "multiworker":
        return tf.distribute.MultiWorkerMirroredStrategy()
    raise ValueError(f"unknown strategy {name!r}; expected default, mirrored or multiworker")


def worker_shard(strategy) -> int:
    """This worker's index among the cluster's workers (0 on one machine)."""
    resolver = getattr(strategy, "cluster_resolver", None)
    return int(resolver.task_id) if resolver is not None and resolver.task_id is not None else 0


def train_general(
    config: dict,
    model_dir: Path,
    results_dir: Path,
    strategy_name: str = "default",
    verbose: int | str = "auto",
    cpu_devices: int = 1,
    recorded: tuple[np.ndarray, np.ndarray] | None = None,
    initial_models: tuple | None = None,
) -> tuple[keras.Model, keras.Model, dict]:
    """Train the generalist on the stream; returns the palm and fingers models (physical units) and a summary.
    ``recorded``: a unit's labelled windows and poses mixed into every batch (window_dataset).
    ``initial_models``: the (palm, fingers) models of ``training.initial_run`` to start from (fine-tuning).

    Resumable: BackupAndRestore keeps the last finished epoch under
    ``model_dir/backup/general``; the stream resumes at that epoch's batches.
    A run whose models and full history exist is loaded instead.
    """
    import tensorflow as tf

    train_cfg, stream_cfg = config["training"], config["stream"]
    history_path = results_dir / "history_general.csv"
    epochs, steps = int(train_cfg["epochs"]), int(stream_cfg["batches_per_epoch"])
    finished = finished_models(model_dir, history_path, epochs)
    if finished is not None:
        return finished
    strategy = strategy_for(strategy_name, cpu_devices)
    keras.utils.set_random_seed(int(train_cfg["seed"]))
    source = clip_simulator(config)
    if int(config["model"]["n_markers"]) != source.simulator.n_markers:
        raise ValueError(
            f"model.n_markers is {config['model']['n_markers']}, but the simulated tracker has "
            f"{source.simulator.n_markers} markers"
        )
    scaling = TargetScaling.for_motion(source.motion, source.simulator.hand)
    x_val, pose_val = validation_set(source, config)
    backup = model_dir / "backup" / "general"
    start_epoch = restored_epoch(backup)
    if start_epoch == 0 and history_path.exists():
        history_path.unlink()  # a fresh start: drop an old history
    batch = stream_cfg["clips_per_batch"] * stream_cfg["windows_per_clip"]
    data = window_dataset(
        source,
        scaling,
        config,
        start_epoch * steps,
        (epochs - start_epoch) * steps,
        shard=worker_shard(strategy),
        recorded=recorded,
    )
    with strategy.scope():
        network = compiled_network(
            config, source.simulator.n_markers, x_val, initial_models if start_epoch == 0 else None
        )
    results_dir.mkdir(parents=True, exist_ok=True)
    verbose, shown = fit_verbosity("general", verbose)
    callbacks = [
        keras.callbacks.BackupAndRestore(str(backup)),
        ValidationScores(x_val, pose_val, scaling, steps * batch, history_path),
        *shown,
    ]
    log.info(
        "general: %s network, %d epochs x %d batches of %d simulated windows, from epoch %d",
        config["model"]["architecture"],
        epochs,
        steps,
        batch,
        start_epoch + 1,
    )
    started = time.monotonic()
    network.fit(
        data,
        epochs=epochs,
        steps_per_epoch=steps,
        validation_data=(x_val, scaling.encode(pose_val)),
        shuffle=False,
        validation_batch_size=1024,
        callbacks=callbacks,
        verbose=verbose,
    )
    palm, fingers = physical_models(network, scaling)
    save_keras(palm, model_dir / "palm.keras")
    save_keras(fingers, model_dir / "fingers.keras")
    drop_backup(model_dir, backup)
    summary = {
        "epochs": epochs,
        "windows_per_epoch": steps * batch,
        "seconds_this_session": time.monotonic() - started,
        "replicas": strategy.num_replicas_in_sync,
        "tf": tf.__version__,
    }
    return palm, fingers, summary


def finished_models(model_dir: Path, history_path: Path, epochs: int) -> tuple | None:
    """(palm, fingers, summary) of a run whose models and full history exist, else None."""
    palm_path, fingers_path = model_dir / "palm.keras", model_dir / "fingers.keras"
    if not (palm_path.exists() and fingers_path.exists() and history_path.exists()):
        return None
    done = pd.read_csv(history_path)["epoch"].nunique()
    if done < epochs:
        return None
    log.info("general: already trained (%d epochs): loading %s", done, model_dir)
    return keras.saving.load_model(palm_path), keras.saving.load_model(fingers_path), {"epochs": done}


def compiled_network(config: dict, n_markers: int, x_val: np.ndarray, initial_models: tuple | None) -> keras.Model:
    """The generalist network with its input statistics, compiled with the warm-up and cosine schedule; it starts
    from ``initial_models``' weights when given (fine-tuning from ``training.initial_run``)."""
    train_cfg = config["training"]
    total = int(train_cfg["epochs"]) * int(config["stream"]["batches_per_epoch"])
    network = build_general_network(config["model"], n_markers, config["preprocess"]["history"])
    set_input_statistics(network, x_val)
    if initial_models is not None:
        load_run_weights(network, initial_models, train_cfg.get("initial_run"))
    schedule = keras.optimizers.schedules.CosineDecay(
        0.0,
        decay_steps=max(total - int(train_cfg["warmup_batches"]), 1),
        alpha=float(train_cfg["final_learning_rate_fraction"]),
        warmup_target=float(train_cfg["learning_rate"]),
        warmup_steps=int(train_cfg["warmup_batches"]),
    )
    network.compile(
        optimizer=make_optimizer(train_cfg["optimizer"], schedule),
        loss=train_cfg["loss"],
        jit_compile=bool(train_cfg["jit_compile"]),
    )
    return network
