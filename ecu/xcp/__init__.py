"""XCP on CAN (ASAM MCD-1 XCP 1.x) slave of the ECU: measurement, calibration pages and dynamic DAQ.

``protocol`` holds the standard's codes, ``config`` the typed settings, ``memory`` the memory image the slave
serves (MEASUREMENTs and CHARACTERISTICs at fixed addresses), ``daq`` the DAQ lists, ``slave`` the command
processor driven from the ECU cycle and ``a2l`` the A2L file generated from the same image.
"""
