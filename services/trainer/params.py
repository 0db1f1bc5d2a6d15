"""How Gamma is trained, in a module of its own: the flags of rws eval and the trainer read it without importing
torch (services.trainer.projection does)."""
from __future__ import annotations

from dataclasses import dataclass

from common.params import non_negative_int, param, positive_int

LOSSES = ("soft", "standard")       # see projection.soft_triplet_loss and triplet_loss
INITS = ("pca", "random")           # see projection.new_projection


@dataclass
class TrainParams:
    """How Gamma is trained (each field's help says what it means)."""

    loss: str = param("soft", choices=LOSSES,
                      help="'soft' (the paper's, margin alpha * conf) or 'standard' (margin alpha)")
    alpha: float = param(2.0, help="triplet margin, in units of the standardised input (the features are scaled "
                                   "to unit mean squared norm before Gamma, so alpha relates to typical distances "
                                   "of about sqrt(2)); the paper's 10 was in raw ResNet units")
    lr: float = param(0.05, help="SGD learning rate (the paper: 0.01; 0.05 reaches the same loss in a fifth of the "
                                 "steps on our benchmark)")
    momentum: float = param(0.9, help="SGD momentum")
    weight_decay: float = param(0.0, help="SGD weight decay")
    epochs: int = param(10, type=positive_int,
                        help="passes over the triplets of a training run (the live trainer: of a fresh batch, the "
                             "one on the settled graph). 10: on the turntable benchmark (10 seeds) the soft loss "
                             "holds its accuracy from 5 to 15 epochs while the standard loss degrades (it keeps "
                             "pushing on the noisy triplets with a full margin), so 10 lets the confidence show; "
                             "5 gave ties")
    batch_size: int = param(256, type=positive_int, help="triplets per SGD step")
    init: str = param("pca", choices=INITS,
                      help="'pca' (start from the PCA projection, see Projection.init_pca) or 'random' (PyTorch's "
                           "default initialisation, as in the paper)")
    hidden_dim: int = param(512, type=positive_int, help="hidden width of Gamma (the paper: 512)")
    out_dim: int = param(128, type=positive_int, help="embedding size of Gamma (the paper: 128)")
    # off since measured again (README, "False negatives"): from 0.6 points better to 1.2 worse on seven
    # development sets, 2.3 worse on average on the 3-category subsets of fruits360
    cancel_false_negatives: bool = param(
        False, help="ours (the default method and the live trainer): in the second half of a training run's epochs, "
                    "leave out of each step the triplets whose negative lies closer to the anchor than its positive "
                    "in the current Gamma, as likely false negatives (a same-category sequence drawn from the "
                    "walk's complement: about 1 in K of them). The paper's rows always train without it")
    seed: int = param(0, type=non_negative_int, help="seeds initialisation and batch order")
