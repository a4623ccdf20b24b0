# rodyn sim --config config/sim_long.yaml: long episodes for long-horizon evaluation (`rodyn evaluate
# --horizon 64`). Every key not given here keeps its config/sim.yaml default.
max_steps: 500        # control steps per episode at most (Meta-World's limit): up to 125 frames at 20 Hz
tail_steps: 320       # the scripted policy keeps acting for 80 frames after the task is first solved, so a
                      #   window of 2 + 64 frames exists in nearly every episode
