# sarcd on a virtual machine whose scheduler stalls a process for 5-100 ms now and then (this
# project's development and CI machines: see README "Measured"). At the default 5 missed cycles
# such a stall is, correctly, a FeedbackLost fault; the main job (scripts/main.sh) and the
# 10-minute soak use this file so that a run lasts its length and its figures show the misses.
# Do not use it on a real axis: 100 ms of blind holding is far too long for a machine.
loop:
  max_missed_feedback: 100  # cycles (100 ms at 1 kHz)
