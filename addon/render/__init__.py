"""Rendering: frame preparation, the GPU renderers (stored particles, the streaming ensemble and
its passes), the CPU device, the PBVR render engine, the viewport, Cycles and the denoiser.
Imports ``core`` and ``scene``."""
