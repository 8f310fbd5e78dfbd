"""Evaluation of a trained InfoGAIL run: task-blind parts, and the circles task's metrics.

Codes are not identifiable (InfoGAIL may learn code 2 for the expert's mode 0), so every score
first matches codes to modes one-to-one (Hungarian matching) and scores under the best
matching, as the paper's Table 1 does. One job per module:

- :mod:`~infogail_trl.evaluation.matching`: :func:`posterior_accuracy` (Q's code on expert
  pairs against the true modes) and :func:`code_mode_metrics` (modes reproduced, code
  consistency from the mode each rollout followed).
- :mod:`~infogail_trl.evaluation.mode_classifiers`: the paper's Table 1 (chance, K-means, PCA,
  InfoGAIL's Q, SVM, CNN on single (frame, aux, action) pairs, :func:`mode_classifier_table`)
  and the held-out split by demonstration (:func:`split_demos`).
- :mod:`~infogail_trl.evaluation.rollouts`: :func:`rollout_codes`, rollouts with fixed codes.
- :mod:`~infogail_trl.evaluation.evaluate`: :func:`evaluate_codes`, both of the above with a
  task's mode metrics, as one JSON-serialisable dict.
- :mod:`~infogail_trl.evaluation.figures`: :func:`plot_trajectories`,
  :func:`trajectory_figure`, :func:`compare_figure` (PNG, no pyplot).
- :mod:`~infogail_trl.evaluation.driving`: the driving figures (the paper's Figures 3-4):
  :func:`driving_trajectory_figure`, :func:`training_progress_figure`,
  :func:`interpolated_code_figure`, :func:`driving_compare_figure`, :func:`frame_strip_figure`.
- :mod:`~infogail_trl.evaluation.ablation`: the paper's Table 2 (rollout distance per ablation
  row, :func:`table2_rows`, :func:`table2_markdown`, :func:`table2_targets`) and its learning
  curves (:func:`read_scalar_curve`, :func:`learning_curves_figure`).
- :mod:`~infogail_trl.evaluation.feedback`: does a policy respond to an input
  (:func:`input_response`, e.g. its acceleration to its speed; :func:`mean_action`) and do the
  demonstrations show that feedback (:func:`action_input_correlation`, within episodes); how
  well the mean action fits the demonstrations' (:func:`action_fit`, :func:`code_averaged_action`).
- :mod:`~infogail_trl.evaluation.report`: :func:`write_report` (``report.md``,
  ``metrics.json``).
- :mod:`~infogail_trl.evaluation.circles`: the circles task's metrics (:func:`fit_circle`,
  :func:`circle_mode_metrics`, :func:`trajectory_positions`, :func:`evaluate_circles`), used by
  :class:`~infogail_trl.tasks.circles.CirclesTask`.
"""

from infogail_trl.evaluation.ablation import (
    PAPER_TABLE2,
    TABLE2_LABELS,
    TABLE2_ORDER,
    distance_metrics,
    learning_curves_figure,
    read_scalar_curve,
    table2_markdown,
    table2_rows,
    table2_targets,
)
from infogail_trl.evaluation.circles import (
    DEGENERATE_RADIUS,
    circle_mode_metrics,
    evaluate_circles,
    fit_circle,
    trajectory_positions,
)
from infogail_trl.evaluation.driving import (
    LaneLine,
    driving_compare_figure,
    driving_trajectory_figure,
    frame_strip_figure,
    interpolated_code_figure,
    road_lines,
    scenario_road_lines,
    straight_road_lines,
    strip_frames,
    training_progress_figure,
)
from infogail_trl.evaluation.evaluate import (
    CODE_SELECTION_METRICS,
    POSTERIOR_METRICS,
    ModeMetrics,
    evaluate_codes,
    selects_codes,
)
from infogail_trl.evaluation.feedback import (
    action_fit,
    action_input_correlation,
    code_averaged_action,
    input_response,
    mean_action,
)
from infogail_trl.evaluation.figures import (
    compare_figure,
    new_figure,
    plot_trajectories,
    save_figure,
    trajectory_figure,
)
from infogail_trl.evaluation.matching import (
    CodePredictor,
    code_mode_metrics,
    match_codes,
    posterior_accuracy,
)
from infogail_trl.evaluation.mode_classifiers import (
    METHODS,
    PAPER_TABLE1_PASS,
    FittedClassifier,
    PairFeatures,
    SmallCNN,
    fit_cnn,
    fit_kmeans,
    fit_pca_clusters,
    fit_svm,
    heldout_accuracy,
    mode_classifier_markdown,
    mode_classifier_table,
    split_by_demonstration,
    split_demos,
)
from infogail_trl.evaluation.report import REQUIRED_METRICS, write_report
from infogail_trl.evaluation.rollouts import find_latent, rollout_codes

__all__ = [
    "CODE_SELECTION_METRICS",
    "POSTERIOR_METRICS",
    "DEGENERATE_RADIUS",
    "METHODS",
    "PAPER_TABLE1_PASS",
    "REQUIRED_METRICS",
    "CodePredictor",
    "FittedClassifier",
    "ModeMetrics",
    "PairFeatures",
    "SmallCNN",
    "circle_mode_metrics",
    "code_mode_metrics",
    "compare_figure",
    "evaluate_circles",
    "evaluate_codes",
    "find_latent",
    "fit_circle",
    "fit_cnn",
    "fit_kmeans",
    "fit_pca_clusters",
    "fit_svm",
    "heldout_accuracy",
    "match_codes",
    "mode_classifier_markdown",
    "mode_classifier_table",
    "new_figure",
    "plot_trajectories",
    "posterior_accuracy",
    "rollout_codes",
    "selects_codes",
    "save_figure",
    "split_by_demonstration",
    "split_demos",
    "trajectory_figure",
    "trajectory_positions",
    "write_report",
    # feedback diagnostics
    "action_fit",
    "action_input_correlation",
    "code_averaged_action",
    "input_response",
    "mean_action",
    # driving figures
    "LaneLine",
    "driving_compare_figure",
    "driving_trajectory_figure",
    "frame_strip_figure",
    "interpolated_code_figure",
    "road_lines",
    "scenario_road_lines",
    "straight_road_lines",
    "strip_frames",
    "training_progress_figure",
    # Table 2 (ablation)
    "PAPER_TABLE2",
    "TABLE2_LABELS",
    "TABLE2_ORDER",
    "distance_metrics",
    "learning_curves_figure",
    "read_scalar_curve",
    "table2_markdown",
    "table2_rows",
    "table2_targets",
]
