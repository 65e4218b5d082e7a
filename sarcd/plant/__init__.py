"""The physics: DC motor, friction, encoder and plant; pure code, no bus, CLI or daemon."""
