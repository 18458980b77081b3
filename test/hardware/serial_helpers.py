"""Helpers shared by the tests that run SerialBackend against a device over a pty (the
Python emulator in test_emulator.py, the C firmware in test_firmware.py)."""


def stream(backend, n, voltage_v=None, timeout_s=1.0):
    """Read n samples, writing ``voltage_v`` after each (None: write nothing)."""
    samples = []
    while len(samples) < n:
        sample = backend.read(timeout_s)
        assert sample is not None, f"no State within {timeout_s} s: {backend.diagnostics()}"
        samples.append(sample)
        if voltage_v is not None:
            backend.write(voltage_v)
    return samples
