# The four networks as MLPs on a vector state (circles), everything concatenated: the default.
# (Keys absent here take the builders' defaults: layout concat, the conv trunks of
# configs/model/visual.yaml; a run folder's config.yaml written before this group existed
# holds exactly these keys.)
hidden: [128, 128]
critic_hidden: [128, 128]
posterior_hidden: [128, 128]
activation: tanh
# piecewise-linear: a weight-clipped WGAN critic with tanh units collapses to a linear map
critic_activation: leaky_relu
posterior_activation: tanh
log_std: -2.0
learn_std: false
bounded: false
