# sarcd in the emulated vcan guest (tests/vcan/inside.sh). Python runs 13-50x slower there than
# on the host, and starting any process (cansend, candump) stalls both sarcd and the emulator
# for tens of milliseconds: the guest tests behaviour over real SocketCAN, not timing.
loop:
  rate_hz: 50.0             # Hz: no overrun in 250 cycles there; 100 and 200 Hz overran 20%
  max_missed_feedback: 25   # cycles (0.5 s): rides through the guest's stalls
