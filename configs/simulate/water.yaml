# Turbidity presets of `vbm simulate` (vbm/simulate/water.py). Wide-band coefficients per
# channel [red, green, blue], in 1/m, for the revised underwater image formation model of
# Akkaynak & Treibitz (CVPR 2018): beta_D attenuates the direct signal, beta_B sets how fast
# backscatter saturates with range, B_inf is the veiling light (relative to the ambient light
# at the camera), K_d is the diffuse attenuation of the downwelling light with depth.
# Values follow the ranges of Akkaynak et al. (CVPR 2017, Fig. 3: Jerlov types I–9C) and
# Solonenko & Mobley (Appl. Opt. 2015); red is absorbed most in clear water, blue in turbid
# coastal water rich in dissolved organic matter.
presets:
  tap:          # filtered tap water in a plastic basin (pure-water absorption; almost no particles)
    beta_D: [0.36, 0.07, 0.03]
    beta_B: [0.02, 0.02, 0.03]
    B_inf:  [0.02, 0.05, 0.07]
    K_d:    [0.36, 0.07, 0.03]
  clear:        # Jerlov type I-II open ocean / clear reef water
    beta_D: [0.45, 0.10, 0.07]
    beta_B: [0.20, 0.10, 0.08]
    B_inf:  [0.02, 0.18, 0.30]
    K_d:    [0.40, 0.08, 0.05]
  coastal:      # Jerlov 3C-5C coastal water: green cast, a few metres of visibility
    beta_D: [0.65, 0.38, 0.48]
    beta_B: [0.45, 0.35, 0.40]
    B_inf:  [0.05, 0.28, 0.24]
    K_d:    [0.55, 0.25, 0.35]
  turbid:       # Jerlov 7C-9C harbour / estuary: brown-green haze, ~1-2 m visibility
    beta_D: [1.30, 1.10, 1.50]
    beta_B: [1.10, 1.00, 1.20]
    B_inf:  [0.14, 0.26, 0.16]
    K_d:    [1.00, 0.80, 1.10]
