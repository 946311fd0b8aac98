"""clnerf bench: a device-portable benchmark of speed and accuracy.

``clnerf bench [--quick]`` (or ``python tools/bench.py``) measures, on any
OpenCL device:

- the device's own ceilings (:mod:`.ceilings`);
- every stage forward and backward, timed by OpenCL profiling events, as
  GFLOP/s or GB/s and a fraction of those ceilings, beside torch in the same
  run, with the error of float32 and build-option variants against float64
  (:mod:`.cases`, :mod:`.stages`);
- quadrature work-precision on analytic density fields with exact ray
  integrals (:mod:`.quadrature`);
- held-out PSNR against training time, clnerf and torch (:mod:`.curves`);

and writes a JSON report, Markdown tables, PNG plots and a summary
(:mod:`.report`; the JSON shape is documented there).
"""
