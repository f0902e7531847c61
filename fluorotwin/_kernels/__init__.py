"""Private fusion kernels behind `fluorotwin.backproject` (not public API).

* `problem`: the validated, kernel-ready form of one back-projection call, the float32 arithmetic that
  every backend reproduces bit for bit, and the conservative cell bounds of the hierarchical method.
* `fusion_torch`: the pure-torch backend (CPU and CUDA).
* `fusion_numba`: the fused CPU backend (optional extra `fluorotwin[fast]`).
"""
