"""maglev_rt: real-time MPC daemon for the Feedback Magnetic Levitation System."""

__version__ = "0.1.0"
