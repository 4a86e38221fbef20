"""``python -m worker``: one RQ worker process on ``MESHGEN_REDIS_URL``."""

from worker.runner import main

main()
