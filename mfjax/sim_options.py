"""Names of the simulator's numerical choices, importable without jax.

`SimParams` validates its fields against these, and the scripts' argument parsers offer
them as choices before jax is imported (so `--help` and a bad flag answer at once).
"""

STRETCH_SOLVERS = ("jacobi", "gauss_seidel")
# auto: the fused Pallas kernel on GPUs, the XLA passes elsewhere
STRETCH_KERNELS = ("auto", "xla", "pallas")
