"""The rotor-layout design optimiser of the paper (Sec. IV), reproduced and fast."""
