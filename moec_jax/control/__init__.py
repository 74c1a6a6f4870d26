"""The controller at run time (Sec. 3.1-3.3): the jitted scan over vmapped worlds, failure
detection (App. A.3), the judge as a host callback (Eq. 8) and the attribution log (Fig. 4)."""
