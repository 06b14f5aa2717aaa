"""Learning and evaluation side: evaluation of policies now, the QMIX trainer later."""
