"""Robot-side packages: the SDK, the MuJoCo simulator and the experiment runner."""
