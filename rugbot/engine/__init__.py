"""The training engine's named options beside the paper's path, one module each.

* :mod:`~rugbot.engine.config` -- :func:`~rugbot.engine.config.resolve`, the one place ``params.train``
  becomes the :class:`~rugbot.engine.config.EngineConfig` a run trains with (and is keyed by);
* :mod:`~rugbot.engine.precision` -- the forward pass in fp32, bf16 autocast or bf16 master weights;
* :mod:`~rugbot.engine.dropout` -- packed and fused (C) dropout masks;
* :mod:`~rugbot.engine.attention` -- the matmul and fused (C) attention cores;
* :mod:`~rugbot.engine.lstm` -- the fused (C) LSTM layer;
* :mod:`~rugbot.engine.calibration` -- which kernel ``attention: auto`` / ``lstm_kernel: auto`` pick on
  this machine (timed once, cached);
* :mod:`~rugbot.engine.averaging` -- which weights a run keeps (last, best_val, swa, ema).

The paper's loop is :func:`rugbot.train.fit`; its models are in :mod:`rugbot.models`.
"""
