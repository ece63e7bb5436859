"""Historical-backtracking labeller: t_fail, t_stop by batched counterfactual e-stop replays, risk
curves and datasets on disk (paper Sec. IV-A, appendix "Splines" and "Data Post-processing").

Typical use::

    import jax
    from prefail_jax import sim, labeling

    cfg = sim.SimConfig()
    scenarios = sim.sample_scenarios(jax.random.key(0), cfg, 32)
    labeler = labeling.Labeler(sim.Simulator(cfg))
    rollout, labels = labeler.label_scenarios(scenarios)
    print(labels.t_fail, labels.t_stop)
"""

from prefail_jax.labeling.config import PRESETS, DatasetConfig, LabelConfig, preset
from prefail_jax.labeling.curves import CURVES, class_labels, risk_curve, risk_curves
from prefail_jax.labeling.dataset import (SPLITS, Dataset, DatasetError, load_dataset,
                                          stratified_split)
from prefail_jax.labeling.labeler import Labeler, Labels, label_batch
from prefail_jax.labeling.pipeline import generate_dataset
from prefail_jax.labeling.search import STRATEGIES, SearchResult, expected_rounds, search_stop_frames

__all__ = [
    "CURVES", "PRESETS", "SPLITS", "STRATEGIES", "Dataset", "DatasetConfig", "DatasetError",
    "LabelConfig", "Labeler", "Labels", "SearchResult", "class_labels", "expected_rounds",
    "generate_dataset", "label_batch", "load_dataset", "preset", "risk_curve", "risk_curves",
    "search_stop_frames", "stratified_split",
]
