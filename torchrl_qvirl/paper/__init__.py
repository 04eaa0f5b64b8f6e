"""The paper's tables and the reproduction's bookkeeping, not components: the numbers quoted from the paper
(:mod:`torchrl_qvirl.paper.tables`), the reference returns measured here, and the tables and figures that set
the recipes' results beside them (classic control, Fig. 2; MuJoCo, Table 1; Safety Gymnasium, Tables 2 and 3;
reward transfer)."""
from torchrl_qvirl.paper.classic_control import (
    CLASSIC_CONTROL_RETURNS,
    classic_control_markdown,
    classic_control_references,
    plot_classic_control,
    summarise_classic_control,
)
from torchrl_qvirl.paper.mujoco import mujoco_table_markdown, normalised_score
from torchrl_qvirl.paper.reward_transfer import (
    plot_reward_transfer,
    reward_transfer_table,
    summarise_transfer,
    transfer_goal_met,
)
from torchrl_qvirl.paper.safety import (
    comparison_markdown,
    plot_safety_table,
    pool_seeds,
    risk_averse_goal,
    safety_table_markdown,
)
from torchrl_qvirl.paper.tables import PAPER_TABLE1, PAPER_TABLE1_TOTALS, PAPER_TABLE3, PAPER_TARGETS

__all__ = [
    "CLASSIC_CONTROL_RETURNS",
    "PAPER_TABLE1",
    "PAPER_TABLE1_TOTALS",
    "PAPER_TABLE3",
    "PAPER_TARGETS",
    "classic_control_markdown",
    "classic_control_references",
    "comparison_markdown",
    "mujoco_table_markdown",
    "normalised_score",
    "plot_classic_control",
    "plot_reward_transfer",
    "plot_safety_table",
    "pool_seeds",
    "reward_transfer_table",
    "risk_averse_goal",
    "safety_table_markdown",
    "summarise_classic_control",
    "summarise_transfer",
    "transfer_goal_met",
]
