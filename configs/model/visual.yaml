# The authors' visual networks (ermongroup/InfoGAIL models.py; docs: /work/shared/REFERENCE.md):
#   policy pi: features [C, h, w] -> conv 256 3x3 -> conv 256 3x3 stride 2 -> flatten, concat aux
#     -> dense 256 -> dense 128, + dense 128 of the code (added, not concatenated) -> action head
#   value V: the same trunk, the code concatenated with aux (the authors' baseline)
#   critic D, posterior Q: the small frame -> conv 32/64/128 3x3 stride 2 -> concat aux, action
#     -> dense 256 -> 128 -> 1 score (D) or a softmax over the codes (Q); no code input to D
# LeakyReLU everywhere, with Keras' negative slope 0.3 (the authors' LeakyReLU()).
# Select with `model=visual`; every key can be overridden (e.g. model.layout=concat).
hidden: [256, 128]
critic_hidden: [256, 128]
posterior_hidden: [256, 128]
activation: leaky_relu_0.3
critic_activation: leaky_relu_0.3
posterior_activation: leaky_relu_0.3
# concat | additive: how the policy (layout) and the value (value_layout) read the code
layout: additive
value_layout: concat
# conv trunks (unpadded 3x3) on image / feature-map states; vector states have none
conv_channels: [256, 256]
conv_strides: [1, 2]
critic_conv_channels: [32, 64, 128]
critic_conv_strides: [2, 2, 2]
posterior_conv_channels: [32, 64, 128]
posterior_conv_strides: [2, 2, 2]
# the aux entries the policy reads (null: all; driving aux = [speed, previous action (2), the one
# before (2), crash flag]); D, Q and V read all of it. E.g. [0, 5]: no previous actions (a
# departure from the authors, against the "copycat" failure: README, turn)
policy_aux_index: null
# the aux and action entries Q reads (null: all; action = [acceleration, steering]). E.g. aux
# [2, 4, 5] and action [1]: Q sees the frame, the steering and the crash flag but not the speed
# or the acceleration, so the codes cannot be told apart by speed (README, turn: measured there,
# the speed split went, the scores did not rise: not adopted). null: the authors' Q reads all
posterior_aux_index: null
posterior_action_index: null
# D standardizes its vector inputs (aux, action) by the expert's per-entry mean and sd (set
# before training; saved with D's weights). Under the WGAN weight clipping D is otherwise blind
# to the speed and the action (README, turn: measured there, it did not help, not adopted).
# null (or false): the authors' raw inputs
critic_standardize_vectors: null
# fixed log-std per action [acceleration, steering]: log of the scripted experts' per-step
# noise (0.06 acc, 0.08 steer; the authors used about -3.5 accel, -2.8 steer)
log_std: [-2.8, -2.5]
learn_std: false
# actions in [-1, 1]^2 (highway-env's ContinuousAction) through a TanhNormal
bounded: true
# the output layer starts near zero, N(0, 1e-4^2) weights and zero biases, as the authors'
head_init_std: 1.0e-4
