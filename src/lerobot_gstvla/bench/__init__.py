"""GST-VLA benchmarks, one place (README "Measured" and the docs pages take their numbers from here).

- ``timing``: the one clock (``time_ms``: warm-up, repeats, CUDA sync; median and min) and the machine
  references (float32 matmul peak, device memory bandwidth, peak CUDA memory);
- tables: ``lerobot_gstvla.analysis.tables.format_table``, the one table printer (shared with the scripts);
- sections, each ``run(quick) -> list[dict]``: ``gst`` (GST and renderer at paper sizes), ``reasoning``
  (DA-CoT generation with and without the KV cache), ``expert`` (flow ODE, encoders, a training step),
  ``latency`` (one inference split into encode / GST / DA-CoT / flow ODE);
- ``cli``: the driver over the sections (``gstvla-bench``, ``python -m lerobot_gstvla.bench``);
- ``gpu``: the paper preset in bf16 on one CUDA device (``python -m lerobot_gstvla.bench.gpu``).
"""
