"""Plan-R1 (Tang et al., arXiv 2505.17659): its motion-token network in plain PyTorch, output-identical to the
released code (:mod:`.model`), and the padded input batch it reads (:mod:`.inputs`)."""

from .inputs import PlanR1Inputs, cat, empty

__all__ = ["PlanR1Inputs", "cat", "empty"]
