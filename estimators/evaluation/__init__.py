"""Evaluation tools of the estimators — not part of the estimation itself.

- ``broad``: the BROAD dataset's loader and official error metric;
- ``benchmark``: the project's methods beside VQF and x-io Fusion on BROAD trials
  (``bodycap bench accuracy``);
- ``simulation``: synthetic single-sensor recordings with a known truth (the seed paper's
  rotation-table experiment), for tests and the demo.

Nothing here is imported by ``estimators`` itself; nothing here imports the server or the API.
"""
