"""Pure numerical core of the prosthesis control stack (never imports rclpy).

Azimi, Simon and Richter, "Robust Adaptive Impedance Control of a Prosthetic Leg",
ASME DSCC 2015: leg model and treadmill contact (Eqs. 1–7, 13–15), target impedance
model and adaptive sliding controller (Eqs. 8–12, 20–27), cost (Eqs. 30–34).
"""
