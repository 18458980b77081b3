# RT-TDMPC at its CPU preset (TDMPCConfig.cpu_preset()): a decision in
# about one control period on one core of a 2-core CPU; every field not named here is
# the published default (config/train.yaml).

algorithm: rttdmpc
tdmpc:
  mlp_hidden: 96
  iterations: 4
  samples: 128
  elites: 32
