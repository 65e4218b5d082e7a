# sarcd in the emulated vcan guest (tests/vcan/inside.sh). Python runs 13-50x slower there than
# on the host, and starting any process (cansend, candump) stalls both sarcd and the emulator
# for tens of milliseconds: the guest tests behaviour over real SocketCAN, not timing.
# 25 Hz: at 50 Hz a quiet guest overran none of 250 cycles, but beside a CPU hog on the host
# sarcd's loop took 10-24 ms of the guest's CPU per 20 ms cycle, overran 30-80 % of its slots
# and once lost 25 feedbacks in a row (CiA 402); 100 and 200 Hz overran 20 % even quiet.
loop:
  rate_hz: 25.0             # Hz
  max_missed_feedback: 25   # cycles (1 s): rides through the guest's stalls
