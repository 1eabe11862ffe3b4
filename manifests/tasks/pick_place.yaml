# The paper's pick-and-place protocol: one object per scene, 4 start cells x 6 trials, container to the right.
# Loaded by dppipe.sim.tasks.load_suite; each (object, cell) names the registered task "pick-place/<object>".
name: pick-place
kind: pick-place
objects: [bottle, box, ball, towel, teddy]
cells: [0, 1, 2, 3]
trials_per_cell: 6
