"""The job side of the service: queue, task, result store, job records and reaper.

Floors: :mod:`service` imports this package, this package imports :mod:`meshing`, never the
other way. Modules: :mod:`worker.settings` (``MESHGEN_*`` variables), :mod:`worker.store`
(result files), :mod:`worker.records` (durable job records in Redis), :mod:`worker.jobs`
(submit, cancel, delete, the reaper), :mod:`worker.tasks` (the RQ task),
:mod:`worker.runner` (worker processes), :mod:`worker.embedded` (the embedded Redis).
"""
