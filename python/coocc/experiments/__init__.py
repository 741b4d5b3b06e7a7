"""`coocc experiment`: the paper's tables as declared rows, run resumably and reported.

:data:`TABLE_NAMES` lives here, free of torch, so that the command line starts quickly;
:mod:`coocc.experiments.tables` declares each table's rows under these names.
"""

TABLE_NAMES = (
    "modalities",
    "components",
    "fusion",
    "ranges",
    "robustness",
    "miscalib-training",
    "kitti",
    "openocc",
    "curves",
    "gate",
    "controls",
    "efficiency",
)
"""Every ``coocc experiment`` table; ``efficiency`` trains nothing
(:mod:`coocc.experiments.efficiency`)."""
