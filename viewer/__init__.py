"""Viewers of the 3D twin (installed as ``twin.viewer``): they read a run folder's scene
JSON and images only, never stage code.

- :mod:`.run_folder` reads a run folder (``frames/`` or a synthetic ``truth/``), integrates
  the ego's odometry, loads the class meshes and derives what both viewers draw;
- :mod:`.rerun_view` writes a Rerun recording with its blueprint
  (:func:`~.rerun_view.write_recording`), serves it to the web viewer;
- :mod:`.viser_view` serves the scene in the browser with Viser (:class:`~.viser_view.ViserTwin`);
- :mod:`.video` writes the run as an annotated MP4, the camera beside a bird's-eye view
  (:func:`~.video.render_run`, ``twin render``);
- all take their colours from :mod:`twin.palette` and show speeds in the units of
  :mod:`twin.units`;
- :mod:`.screenshots` takes screenshots of both in headless Chromium (docs, browser tests).
"""
