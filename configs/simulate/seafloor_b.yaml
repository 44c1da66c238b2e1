# Background B of the seafloor experiment (seed 000): the rig turns -20° then +40° about z.
extends: seafloor
background: B
