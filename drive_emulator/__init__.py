"""Drive emulator: a DC motor with stick-slip friction behind the sarcd CAN frames."""
