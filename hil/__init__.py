"""hil: the drive interface - CiA 402 drive emulators, the CANopen master, buses and replay."""
