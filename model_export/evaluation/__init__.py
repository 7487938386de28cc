"""Evaluation on benchmark shards, as a library (``gmflow eval`` is its command line,
:mod:`model_export.evaluate`).

- :mod:`.shards`: reading a benchmark's shards (the keys, the large per-sample arrays one shard
  at a time, the stored symmetries);
- :mod:`.config`: :class:`~.config.EvalConfig`, what one evaluation runs and reports;
- :mod:`.objects`: where meshes and symmetries come from, and the VSD scorer;
- :mod:`.refiners`: the refiners under evaluation (the service's loop, PyTorch, classical, initial poses);
- :mod:`.loop`: the metric loop, per-sample errors of a refiner on a benchmark;
- :mod:`.report`: recall tables by visibility, the summary, its markdown and the report folder;
- :mod:`.probes`: the flags and the recall table that the probe scripts share.
"""
