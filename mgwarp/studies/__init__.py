"""The paper's model-recommendation studies (backbone, scale, fusion) as resumable sweeps: ``mgwarp sweep``.

- :mod:`~mgwarp.studies.definitions`: the studies, their variants and the paper's numbers;
- :mod:`~mgwarp.studies.config`: :class:`~mgwarp.studies.config.SweepConfig`, the settings of one sweep;
- :mod:`~mgwarp.studies.runs`: run folders, locks, ``result.json``, training one run, what is left of a study;
- :mod:`~mgwarp.studies.stats`: relative improvement, Welch's t-test, significance;
- :mod:`~mgwarp.studies.tables`: the tables (Markdown, CSV) and loss curves;
- :mod:`~mgwarp.studies.sweep`: a whole sweep, on one device or one worker process per device.
"""
