# Generalisation: an object of the same category with another size (x0.85-1.15), colour and texture.
# Loaded by dppipe.sim.tasks.load_suite; each (object, cell) names the registered task "novel/<object>".
name: novel
kind: novel
objects: [bottle, box, ball, towel, teddy]
cells: [0, 1, 2, 3]
trials_per_cell: 6
