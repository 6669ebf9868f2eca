"""The learning sections: windows, training and its named options, the four models, the experiment
grid (paper §2.1-2.8), read by :mod:`rugbot.windows`, :mod:`rugbot.engine`, :mod:`rugbot.models` and :mod:`rugbot.grid`."""
from __future__ import annotations

from typing import Literal, get_args

from pydantic import Field, field_validator, model_validator

from rugbot.features import ABLATIONS
from rugbot.params.base import _Section


class WindowParams(_Section):
    width: int = Field(11, ge=1, le=201, description="W = 2k+1 frames centred on the labelled frame")

    @field_validator("width")
    @classmethod
    def _odd(cls, v):
        if v % 2 != 1:
            raise ValueError(f"must be odd (W = 2k+1), got {v}")
        return v


# The training engine's options: each list of names is read from its type, never typed again.
Precision = Literal["fp32", "bf16", "bf16_master", "auto"]
DropoutMasks = Literal["torch", "packed", "fused"]
Attention = Literal["sdpa", "matmul", "fused", "auto"]
LstmKernel = Literal["torch", "fused", "auto"]
Device = Literal["auto", "cpu", "cuda"]
Weights = Literal["last", "best_val", "swa", "ema"]
DEVICES, WEIGHTS = (get_args(t) for t in (Device, Weights))
# the kernels themselves; auto picks one of them per machine (rugbot/engine/calibration.py)
ATTENTIONS, LSTM_KERNELS = (tuple(a for a in get_args(t) if a != "auto") for t in (Attention, LstmKernel))


class TrainParams(_Section):
    """Neural training (paper §2.4): Adam 1e-3, batch 512, 12 epochs, weighted cross-entropy."""

    batch_size: int = Field(512, ge=1, le=1_000_000)
    lr: float = Field(1e-3, gt=0, le=1)
    epochs: int = Field(12, ge=1, le=10_000)
    seeds: tuple[int, ...] = Field((0, 1, 2), min_length=1, max_length=100)

    @field_validator("seeds")
    @classmethod
    def _seeds(cls, v):
        if any(x < 0 or x > 2 ** 31 - 1 for x in v):
            raise ValueError(f"seeds must be integers from 0 to 2^31-1 (got {list(v)})")
        dup = sorted({x for x in v if v.count(x) > 1})
        if dup:
            raise ValueError(f"seed(s) {dup} listed twice (each seed is one run)")
        return v
    precision: Precision = Field(
        "fp32", description="fp32 is the paper's; bf16 = per-op autocast; bf16_master = bf16 compute from fp32 master "
                            "weights cast once a step; auto = bf16_master where the CPU has native bf16 "
                            "(avx512_bf16/AMX), else fp32, and bf16 autocast on CUDA (named speed options, "
                            "rugbot/engine/)")
    center_token_only: bool = Field(False, description="Transformer: compute only the centre token in the last layer")
    dropout_masks: DropoutMasks = Field(
        "torch", description="Transformer dropout masks: torch's Bernoulli; the same Bernoulli(1-p) from packed random "
                             "bits; or fused: drawn, applied and recomputed in one C pass (needs a C compiler)")
    attention: Attention = Field(
        "sdpa", description="Transformer attention: F.scaled_dot_product_attention; two batched matmuls with the "
                            "softmax over keys in a key-major layout (faster for T = 11 on CPU; the same function); "
                            "or fused: the whole core (scores, softmax, dropout, values) in one C pass a direction, "
                            "read from and written to the projections' layouts (the same function; its dropout draws "
                            "like dropout_masks: fused; needs a C compiler, windows of at most 64 frames, "
                            "d_model / heads at most 128); or auto: sdpa unless the fastest of them on this machine is more "
                            "than 25 % faster, then the fastest; timed once at the run's shapes and precision and cached "
                            "(rugbot/engine/calibration.py; the run's key holds the one chosen)")
    lstm_kernel: LstmKernel = Field(
        "torch", description="LSTM: torch's nn.LSTM (oneDNN on the CPU), or fused: each layer's input and weight-"
                             "gradient products as one matmul over all frames and the cells in C (the same function; "
                             "needs a C compiler); or auto: torch unless fused is more than 25 % faster on this "
                             "machine, timed once at the run's shapes and precision and cached "
                             "(rugbot/engine/calibration.py; the run's key holds the one chosen)")
    device: Device = Field(
        "auto", description="auto = CUDA when torch sees a GPU, else the CPU; on CUDA the CPU-only options are left out")
    weights: Weights = Field(
        "last", description="which weights a run keeps: the last epoch's (the paper's), the epoch with the best "
                            "validation macro-F1, the mean of the last swa_epochs epochs' weights, or an exponential "
                            "moving average over ema_epochs epochs (named stabilising options, rugbot/engine/averaging.py)")
    swa_epochs: int = Field(4, ge=1, le=10_000, description="weights=swa: average the weights at the end of the last N "
                                                            "epochs (all epochs when there are fewer)")
    ema_epochs: float = Field(1.0, gt=0, le=10_000, description="weights=ema: the moving average's horizon in epochs "
                                                                "(decay 1 - 1/(ema_epochs x batches per epoch))")
    max_train_windows: int | None = Field(None, ge=1, description="subsample training windows (quick profile only)")
    bootstrap: int = Field(1000, ge=0, le=100_000, description="bootstrap resamples over test clips for the 95% interval")
    threads: int | None = Field(None, ge=1, le=1024, description="torch threads for one run; null = all cores")
    eval_batch_size: int = Field(8192, ge=1, le=1_000_000, description="windows per forward pass at evaluation (no effect on results)")


# the named speed options of train: each one's default in TrainParams is the paper's path (the
# faithful path is the code's default), so that path is read from there, never typed again
SPEED_OPTIONS = ("precision", "center_token_only", "dropout_masks", "attention", "lstm_kernel")

# the largest shape attention: fused computes (MAXK, MAXD in rugbot/native/attention.c, in vectors of 8 floats)
FUSED_MAX_FRAMES, FUSED_MAX_HEAD_DIM = 64, 128


def faithful_train() -> dict:
    """The paper's exact training path: every speed option at its default."""
    return {k: TrainParams.model_fields[k].default for k in SPEED_OPTIONS}


class LogRegParams(_Section):
    """scikit-learn LogisticRegression behind a StandardScaler, class_weight='balanced' (paper §2.4)."""

    C: float = Field(1.0, gt=0, le=1e6, description="inverse regularisation strength (scikit-learn default)")
    max_iter: int = Field(300, ge=1, le=100_000, description="lbfgs iterations")
    threads: int | None = Field(None, ge=1, le=1024, description=(
        "BLAS threads of the fit (lbfgs's products): null = as the process has them (OpenBLAS: one per "
        "core, in each of a pool's workers too; the committed runs); 1 = one, host-independent and "
        "6x faster in a pool of two workers at paper scale (benchmarks/logreg_threads.py). lbfgs stops "
        "at max_iter unconverged at paper scale, so the two give different weights; keyed when set"))


class LSTMParams(_Section):
    hidden: int = Field(192, ge=1, le=8192)
    layers: int = Field(2, ge=1, le=16)


class Conv1DParams(_Section):
    channels: tuple[int, int] = (64, 128)
    kernel: int = Field(3, ge=1, le=51)

    @field_validator("channels")
    @classmethod
    def _sizes(cls, v):
        if not all(1 <= c <= 8192 for c in v):
            raise ValueError(f"channels must be between 1 and 8192 (got {list(v)})")
        return v


class TransformerParams(_Section):
    d_model: int = Field(128, ge=1, le=8192)
    layers: int = Field(2, ge=1, le=48)
    heads: int = Field(4, ge=1, le=128)
    ff: int = Field(256, ge=1, le=32768)
    dropout: float = Field(0.1, ge=0, lt=1, description="encoder dropout (PyTorch nn.TransformerEncoderLayer default; the paper names none)")
    positional: Literal["sinusoidal", "none"] = Field(
        "sinusoidal", description="position encoding added after the embedding (Vaswani et al. 2017: sinusoidal)")

    @model_validator(mode="after")
    def _heads_divide(self):
        if self.d_model % self.heads:
            raise ValueError(f"d_model ({self.d_model}) must be divisible by heads ({self.heads})")
        return self


class ModelParams(_Section):
    logreg: LogRegParams = LogRegParams()
    lstm: LSTMParams = LSTMParams()
    conv1d: Conv1DParams = Conv1DParams()
    transformer: TransformerParams = TransformerParams()


MODELS = ("logreg_frame", "logreg_window", "lstm", "conv1d", "transformer")
NEURAL_MODELS = ("lstm", "conv1d", "transformer")   # trained by rugbot.train
REGIMES = ("mixed", "real_only", "synthetic_only")


class ExperimentParams(_Section):
    models: tuple[Literal[MODELS], ...] = Field(MODELS, min_length=1)
    regimes: tuple[Literal[REGIMES], ...] = Field(REGIMES, min_length=1)
    ablations: tuple[Literal[tuple(ABLATIONS)], ...] = Field(tuple(ABLATIONS), min_length=1)

    @field_validator("models", "regimes", "ablations")
    @classmethod
    def _distinct(cls, v):
        dup = sorted({x for x in v if v.count(x) > 1})
        if dup:
            raise ValueError(f"listed twice: {', '.join(dup)}")
        return v

    @model_validator(mode="after")
    def _baseline_present(self):
        if "full" not in self.ablations:
            raise ValueError("ablations must include 'full' (every ablation is scored against it)")
        return self

    executor: Literal["local", "dask"] = "local"
    dask_address: str | None = Field(None, description="scheduler address of an existing Dask cluster")
    dask_timeout_s: float = Field(10, gt=0, le=600, description="give up on a Dask scheduler that does not answer within this")
    workers: int = Field(2, ge=1, le=256, description="local executor: independent runs in parallel")
    whole_grid_first: bool = Field(
        True, description="notebook 04 trains every section's runs in one pool, longest first, so no core idles "
                          "at the end of a section while another section's runs wait (05-08 then read the run store)")
