"""ADIS16405 register map and output scale factors (ADIS16405 datasheet Rev. B; docs/devices.md).

Shared by the driver and by the emulator in `gyrogate.sim` (which imports constants only).
"""

from __future__ import annotations

# Output registers (read-only), in burst-read order after SUPPLY_OUT.
FLASH_CNT = 0x00
SUPPLY_OUT = 0x02
XGYRO_OUT = 0x04
YGYRO_OUT = 0x06
ZGYRO_OUT = 0x08
XACCL_OUT = 0x0A
YACCL_OUT = 0x0C
ZACCL_OUT = 0x0E
XMAGN_OUT = 0x10
YMAGN_OUT = 0x12
ZMAGN_OUT = 0x14
TEMP_OUT = 0x16
AUX_ADC = 0x18
# Calibration and control registers.
XGYRO_OFF = 0x1A
YGYRO_OFF = 0x1C
ZGYRO_OFF = 0x1E
XACCL_OFF = 0x20
YACCL_OFF = 0x22
ZACCL_OFF = 0x24
XMAGN_HIF = 0x26
YMAGN_HIF = 0x28
ZMAGN_HIF = 0x2A
XMAGN_SIF = 0x2C
YMAGN_SIF = 0x2E
ZMAGN_SIF = 0x30
GPIO_CTRL = 0x32
MSC_CTRL = 0x34
SMPL_PRD = 0x36
SENS_AVG = 0x38
SLP_CNT = 0x3A
DIAG_STAT = 0x3C
GLOB_CMD = 0x3E
ALM_MAG1 = 0x40
ALM_MAG2 = 0x42
ALM_SMPL1 = 0x44
ALM_SMPL2 = 0x46
ALM_CTRL = 0x48
AUX_DAC = 0x4A
PROD_ID = 0x56

PRODUCT_ID = 0x4015  # 16405 decimal
BURST_CMD = 0x3E00
BURST_REGISTERS = (
    SUPPLY_OUT,
    XGYRO_OUT,
    YGYRO_OUT,
    ZGYRO_OUT,
    XACCL_OUT,
    YACCL_OUT,
    ZACCL_OUT,
    XMAGN_OUT,
    YMAGN_OUT,
    ZMAGN_OUT,
    TEMP_OUT,
    AUX_ADC,
)
BURST_WORDS = len(BURST_REGISTERS)

# Flags carried by every output register.
FLAG_ND = 1 << 15  # new data since the last read of this register
FLAG_EA = 1 << 14  # error/alarm: some DIAG_STAT flag is set

# Scale factors, physical units per LSB.
SUPPLY_V_PER_LSB = 2.418e-3
GYRO_DPS_PER_LSB = {300: 0.05, 150: 0.025, 75: 0.0125}  # by SENS_AVG range
ACCEL_G_PER_LSB = 3.33e-3
MAG_GAUSS_PER_LSB = 0.5e-3
TEMP_C_PER_LSB = 0.14
TEMP_C_AT_ZERO = 25.0
AUX_ADC_V_PER_LSB = 805.8e-6

# X/Y/ZGYRO_OFF: 13-bit two's complement bias correction added to the gyro outputs
# (0.0125 deg/s per LSB as read from the datasheet's register table; unconfirmed by a driver).
GYRO_OFF_BITS = 13
GYRO_OFF_DPS_PER_LSB = 0.0125

# Data widths: 14-bit two's complement for inertial/magnetic outputs, 12-bit for TEMP.
INERTIAL_BITS = 14
SUPPLY_BITS = 14
TEMP_BITS = 12
AUX_BITS = 12

# SMPL_PRD time bases; period = base * (N + 1).
SMPL_PRD_BASE_FAST_S = 0.61035e-3
SMPL_PRD_BASE_SLOW_S = 18.921e-3
MAX_SAMPLE_RATE_HZ = 819.2

# SENS_AVG range field (bits 10:8) values.
SENS_AVG_RANGE_BITS = {300: 0b100, 150: 0b010, 75: 0b001}

# DIAG_STAT bits (clear on read).
DIAG_BITS = {
    0: "supply below 4.75 V",
    1: "supply above 5.25 V",
    2: "flash update failed",
    3: "SPI communication failure",
    4: "sensor over range",
    5: "self-test error",
    6: "flash checksum error",
    8: "alarm 1",
    9: "alarm 2",
    10: "Z gyro self-test failed",
    11: "Y gyro self-test failed",
    12: "X gyro self-test failed",
    13: "X accel self-test failed",
    14: "Y accel self-test failed",
    15: "Z accel self-test failed",
}

# GLOB_CMD bits.
GLOB_CMD_AUTONULL = 1 << 0
GLOB_CMD_FACTORY_RESTORE = 1 << 1
GLOB_CMD_DAC_LATCH = 1 << 2
GLOB_CMD_FLASH_UPDATE = 1 << 3
GLOB_CMD_PRECISION_AUTONULL = 1 << 4
GLOB_CMD_RESET = 1 << 7

# MSC_CTRL bits.
MSC_CTRL_SELF_TEST = 1 << 10
MSC_CTRL_DEFAULT = 0x0006

# Timings (datasheet).
STARTUP_S = 0.22
RESET_S = 0.17
SELF_TEST_S = 0.035
STALL_NORMAL_S = 9e-6
