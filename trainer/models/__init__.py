"""Networks: the base pose network and the IK network (DeepSim and its surrogates: trainer.deepsim)."""
