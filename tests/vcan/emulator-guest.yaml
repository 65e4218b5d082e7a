# drive-emulator in the emulated vcan guest (see sarcd-guest.yaml for why it differs).
plant:
  rate_hz: 1000.0           # Hz: the guest cannot integrate 20 kHz in real time
drive:
  watchdog_ms: 200.0        # ms: ten 50 Hz periods, above the guest's stalls
