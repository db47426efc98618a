"""Viewers of the 3D twin (installed as ``twin.viewer``): they read a run folder's scene
JSON and images only, never stage code.

- :mod:`.run_folder` reads a run folder (``frames/`` or a synthetic ``truth/``), integrates
  the ego's odometry, loads the class meshes and derives what both viewers draw;
- :mod:`.rerun_view` writes a Rerun recording with its blueprint
  (:func:`~.rerun_view.write_recording`), serves it to the web viewer;
- :mod:`.viser_view` serves the scene in the browser with Viser (:class:`~.viser_view.ViserTwin`);
- both take their colours from :mod:`twin.palette`;
- :mod:`.screenshots` takes screenshots of both in headless Chromium (docs, browser tests).
"""
