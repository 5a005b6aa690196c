"""The cache of stage artifacts, content-addressed by key, and what runs through it.

    store        Cache: run a stage through the cache (lookup, work dir, publish), Outcome, Entry
    artifacts    an artifact by directory, cache-relative path or key prefix
    keys         a stage run's key: its config, its inputs' keys, the code it runs, hashed
    files        manifests, hashing, temp names, the on-disk layout
    checks       what is refused before and after a stage runs (inputs changed, not writable)
    maintenance  ls, verify and gc
    resume       what a run does with the partial work a killed stage left
    workers      the process pool that runs trainings side by side (``[train] workers``)
"""
