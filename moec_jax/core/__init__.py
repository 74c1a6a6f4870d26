"""The method itself (Sec. 3, App. A): MoECConfig, the expert memory, two-stage routing
(Eq. 3-7), uncertainty (Eq. 16-18), growth (Eq. 9-10), consolidation (Eq. 14-15) and the BC
refinement of merged heads (App. A.4).  Pure functions over named pytrees; nothing here touches
the world, the networks' architecture or the disk."""
