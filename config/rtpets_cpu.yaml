# RT-PETS at its CPU preset (PETSConfig.cpu_preset()): a decision in
# about one control period on one core of a 2-core CPU; every field not named here is
# the published default (config/train.yaml).

algorithm: rtpets
pets:
  hidden_units: 16
  particles: 5
  population: 100
