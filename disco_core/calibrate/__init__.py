"""Geometric and photometric calibration (paper §4.4).

- :mod:`.intrinsics` — camera intrinsics from ChArUco board images (:func:`calibrate_intrinsics`);
- :mod:`.silhouette` — object pose per view by silhouette registration of the lit images
  (:func:`register_views`, :func:`calibrate_pose`);
- :mod:`.projector` — laser projector pose from laser hits and deflections (:func:`fit_projector`,
  :func:`calibrate_projector`);
- :mod:`.photometric` — white balance from a white target (:func:`white_balance`);
- :mod:`.drift` — laser drift from reference-spot revisits, and its correction in processing
  (:func:`calibrate_drift`, :class:`FrameGains`);
- :mod:`.synthetic` — inputs with known answers (board photographs); :mod:`.figures`;
  :mod:`.bench_calibration` (``disco bench calibration``); :mod:`.cli` (``disco calibrate``).

Modules are imported on use (OpenCV is only needed by intrinsics and projector).
"""
