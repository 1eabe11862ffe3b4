# Generalisation: all four cells occupied, one named target (the other three are distractors).
# Loaded by dppipe.sim.tasks.load_suite; each (object, cell) names the registered task "multi-object/<object>".
name: multi-object
kind: multi-object
objects: [bottle, box, ball, towel, teddy]
cells: [0, 1, 2, 3]
trials_per_cell: 6
