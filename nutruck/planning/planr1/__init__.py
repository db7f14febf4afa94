"""Plan-R1 (Tang et al., arXiv 2505.17659): its motion-token network in plain PyTorch, output-identical to the
released code (:mod:`.model`), the padded input batch it reads (:mod:`.inputs`), the autoregressive rollout
with a key/value cache (:mod:`.rollout`) and the checkpoint converter (:mod:`.convert`)."""

from .convert import load_checkpoint, load_original_checkpoint, save_checkpoint
from .inputs import PlanR1Inputs, cat, empty
from .model import PlanR1, PlanR1Config, PlanR1Network, next_token_targets, token_loss
from .rollout import Rollout, rollout, sample_top_k_top_p, transition, vocabulary_table

__all__ = ["PlanR1", "PlanR1Config", "PlanR1Inputs", "PlanR1Network", "Rollout", "cat", "empty", "load_checkpoint",
           "load_original_checkpoint", "next_token_targets", "rollout", "sample_top_k_top_p", "save_checkpoint",
           "token_loss", "transition", "vocabulary_table"]
