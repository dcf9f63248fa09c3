"""Independent command-line runs of one test, two at a time: the suite itself keeps one core of a
2-core machine busy, and each run (a subprocess on one thread) can have the other."""
from concurrent.futures import ThreadPoolExecutor


def side_by_side(*jobs):
    """Call each job (a function of no arguments: a run, or a chain of runs that depend on each other)
    on a thread of its own, at most two at a time; returns their results in order. A job that raised
    raises here, once all have ended."""
    with ThreadPoolExecutor(max_workers=2) as ex:
        futures = [ex.submit(job) for job in jobs]
        return [f.result() for f in futures]
