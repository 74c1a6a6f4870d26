"""Three studies of monolithic control in VoxelCraft (paper Sec. 4.4 Table 3 / Fig. 5, and Fig. 1),
one module each: :mod:`~experiments.studies.sequential` (Table 3), :mod:`~experiments.studies.head_vs_full`
(Fig. 5) and :mod:`~experiments.studies.spread` (Fig. 1), over the shared protocol, budgets and PPO
plumbing of :mod:`~experiments.studies.common`; the command line is :mod:`~experiments.studies.cli`
(``python -m experiments.studies ...``)."""
from experiments.studies.cli import main  # noqa: F401
from experiments.studies.common import (  # noqa: F401
    DEFAULT_BIOMES,
    DEFAULT_ORDER,
    DEFAULT_OUT_DIR,
    LABEL,
    STUDIES,
    StudyConfig,
    chunking,
    study_meta,
    sha1,
    Tracker,
    write_study,
    evaluate_subgoals,
    planned_units,
    reset_worlds,
)
from experiments.studies.head_vs_full import (  # noqa: F401
    head_markdown,
    plot_head_vs_full,
    head_core,
    head_vs_full,
)
from experiments.studies.sequential import (  # noqa: F401
    plot_sequential,
    sequential_markdown,
    sequential_core,
    sequential_finetune,
)
from experiments.studies.spread import (  # noqa: F401
    plot_spread,
    spread_markdown,
    outcome_spread,
    spread_summary,
)
