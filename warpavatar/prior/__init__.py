"""The contact prior, beside the main data flow: hand-press scenarios on the head model
(:mod:`.scenarios`), their XPBD simulation into a dataset of skin displacements
(:mod:`.dataset`), and the linear priors built from it: the per-vertex PCA prior (:mod:`.pca`)
and the contact-centred chart prior (:mod:`.chart`), per kind and in mixtures conditioned on the
contact (:mod:`.mixture`), all built from a dataset in two streaming passes (:mod:`.build`). The avatar fit places one of them to
supervise its contact blend shapes; synth uses the scenarios and the simulation for its
ground truth. See docs/prior.md."""

from .pca import deformation_error, DEFAULT_PRIOR_PATH, FLAME_VERTEX_COUNT, PcaPrior, pca_of_linear_image, event_count, event_chunks, select_events, IncrementalPca, streaming_rank, build_pca, reconstruction_curve, event_sites, site_reconstruction_curve, import_decaf_deforms, load_default_prior, plot_explained_variance, plot_components
from .chart import ChartSurface, ContactChart, ChartPrior, contact_frame, contact_points, contact_vertex, build_chart_prior, chart_reconstruction_curve, chart_reconstruction_by_kind, load_default_chart_prior, DEFAULT_CHART_PRIOR_PATH, PARAMETRISATION, discrete_exponential_map
from .scenarios import SCENARIO_KINDS, ScenarioParams, HeadSurface, sample_scenario, pressed_vertex, presses_target, scenario_hand_frames, scenario_hand_frames_many, offset_for_depth, offsets_for_depth, hand_penetration_depth, classify_contact
from .mixture import contact_conditions, cluster_conditions, ChartMixture
from .build import PRIOR_CURVE_COMPONENTS, DatasetPriors, build_dataset_priors
from .dataset import SimSettings, simulate_deformation, DISPLACEMENT_ENERGY_TAIL, DISPLACEMENT_FLOOR, DATASET_FORMAT, sparse_events, PriorDataset, load_dataset, concatenate_datasets, generate_prior_dataset

__all__ = [
    "deformation_error",
    "DEFAULT_PRIOR_PATH",
    "FLAME_VERTEX_COUNT",
    "PcaPrior",
    "pca_of_linear_image",
    "event_count",
    "event_chunks",
    "select_events",
    "IncrementalPca",
    "streaming_rank",
    "build_pca",
    "reconstruction_curve",
    "event_sites",
    "site_reconstruction_curve",
    "import_decaf_deforms",
    "load_default_prior",
    "plot_explained_variance",
    "plot_components",
    "ChartSurface",
    "ContactChart",
    "ChartPrior",
    "contact_frame",
    "contact_points",
    "contact_vertex",
    "build_chart_prior",
    "chart_reconstruction_curve",
    "chart_reconstruction_by_kind",
    "load_default_chart_prior",
    "DEFAULT_CHART_PRIOR_PATH",
    "PARAMETRISATION",
    "discrete_exponential_map",
    "SCENARIO_KINDS",
    "ScenarioParams",
    "HeadSurface",
    "sample_scenario",
    "pressed_vertex",
    "presses_target",
    "scenario_hand_frames",
    "scenario_hand_frames_many",
    "offset_for_depth",
    "offsets_for_depth",
    "hand_penetration_depth",
    "classify_contact",
    "SimSettings",
    "simulate_deformation",
    "DISPLACEMENT_ENERGY_TAIL",
    "DISPLACEMENT_FLOOR",
    "DATASET_FORMAT",
    "sparse_events",
    "PriorDataset",
    "load_dataset",
    "concatenate_datasets",
    "generate_prior_dataset",
    "contact_conditions",
    "cluster_conditions",
    "ChartMixture",
    "PRIOR_CURVE_COMPONENTS",
    "DatasetPriors",
    "build_dataset_priors",
]
