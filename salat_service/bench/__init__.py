"""The docker benchmark: experiments, geometry and checker, paper data, samplers, demonstrator."""

from .dataset import default_data_root, load_demo_folder, load_paper_dataset, load_queries
from .docker import check, check_details
from .experiments import EXPERIMENTS, Experiment, get_experiment
from .queries import sample_queries
from .synthetic import synthesize

__all__ = [
    "EXPERIMENTS",
    "Experiment",
    "check",
    "check_details",
    "default_data_root",
    "get_experiment",
    "load_demo_folder",
    "load_paper_dataset",
    "load_queries",
    "sample_queries",
    "synthesize",
]
