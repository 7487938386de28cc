"""GMFlow pose-refinement service: the torch-free runtime.

Everything that serving and training must agree on (geometry, rendering, meshes) lives here;
``model_export`` imports it, never the other way round.
"""

__version__ = "0.1.0"
