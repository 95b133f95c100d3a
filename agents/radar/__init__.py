"""FMCW radar: TI demo configs, the on-chip UART point stream and the host-side raw-ADC chain."""
