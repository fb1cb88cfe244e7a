"""The vehicle side and design time: parameters, the model of eq. (1)-(4), observer design
and calibration, the truth plant and driver, simulation, the ECU emulator, campaigns.
Imports `bus` and `firmware_model`, never `diag`."""
