"""Closed-loop control with dynamics-consistency checking (Algorithm 1) and offline evaluation."""
