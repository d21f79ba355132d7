"""ACROBOT's winches over CAN: CANopen CiA 402 drives on python-can, emulated drives, hardware in the loop.

Modules: :mod:`.config` (the ``canopen`` and ``hil`` profile sections),
:mod:`.cia402` (the drive state machine as data), :mod:`.od` (the object
dictionary both sides share), :mod:`.bus` (a canopen network that records
every frame), :mod:`.drives` (SDO access per drive and the drive set's
per-drive constants), :mod:`.monitor` (the lifecycle and the drive monitor),
:mod:`.winches` (the winch backend), :mod:`.emulator` (emulated drives),
:mod:`.hil_drives` (the hil robot's drives in the run's process),
:mod:`.drive_process` (the same drives in a process of their own),
:mod:`.multicast` (the CAN bus between processes),
:mod:`.hil` (the simulated robot driven through the CAN path), :mod:`.backend`
(the factories and ``hw check``).
Importing this package imports nothing heavy; the submodules import canopen.
"""
