"""The refinement benchmark's code (benchmarks/refine_gain.py and the scripts beside it): the refiner
network and Algorithm 1 around it, the comparison of arms with its paired tests, the distilled arm.
Not the product: ``trainer refine`` is :mod:`trainer.refine`.

- :mod:`.refiner`: the refiner network, its warm-up and its joint stage (w/o DeepSim, with DeepSim, FD);
- :mod:`.experiment`: grasp sets made once, warm-ups, arms, McNemar and bootstraps;
- :mod:`.distill`: the refiner distilled from the search's answers.

The names the benchmark scripts use are exported here, with the product's that they build on.
"""

from trainer.deepsim.noise import Noise, calibrate, errors_cm
from trainer.data.grasp_sets import GraspSet, make_grasps
from trainer.labels.configs import Config, simulate_configs, submit_configs

from .experiment import (
    HELDOUT_SEED_OFFSET, NOISE_SEED, PAPER_MJE_CM, PAPER_SMCE_CM, VARIANT_NAMES, Setup, bootstrap_sr_diff, evaluate_arm,
    evaluate_configs, format_rows, held_out_inputs, mcnemar, paired_cluster_bootstrap, pooled_mcnemar, prepare, run_arm,
    warm_up_states,
)
from .refiner import RefineConfig, Refiner, RefineRun, build_refine_run, joint, posed, refine, training_batch, warm_up

__all__ = [
    "Config", "GraspSet", "HELDOUT_SEED_OFFSET", "NOISE_SEED", "Noise", "PAPER_MJE_CM", "PAPER_SMCE_CM", "RefineConfig",
    "VARIANT_NAMES",
    "RefineRun", "Refiner", "Setup", "bootstrap_sr_diff", "build_refine_run", "calibrate", "errors_cm", "evaluate_arm",
    "evaluate_configs", "format_rows", "held_out_inputs", "joint", "make_grasps", "mcnemar", "paired_cluster_bootstrap", "pooled_mcnemar",
    "posed", "prepare", "refine", "run_arm", "simulate_configs", "submit_configs", "training_batch", "warm_up",
    "warm_up_states",
]
