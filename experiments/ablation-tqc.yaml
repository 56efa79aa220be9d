# The quantile mechanism on Hopper-v5 at ablation.yaml's schedule (30,000 steps, 4 seeds, the same
# trial directories' layout): PopSAN with TQC's critic (drop_per_net 2, and 0: every atom kept)
# and QC_SANE with TQC's critic (the paper's future work). If mean-consistent quantiles leave the
# plateau of the quantile-critic runs (best held-out 208-276), the cause is eq. 2-3 collapsing to an
# L1 loss on the mean; if they stay on it, the bounded influence of large TD errors.
#   qcsane sweep experiments/ablation-tqc.yaml --workers 2 && qcsane report runs/ablation --baseline popsan
extends: ablation.yaml
grid: {variant: [popsan-tqc, popsan-tqc-nodrop, qc-sane-tqc]}
