<!--
    The Newell teapot (32 bicubic Bezier patches) in a small studio.

    Parameters: filename (the .bpt file, relative to this scene: by default the teapot shipped
    in the package, mi_bezier/data/teapot.bpt), spp, res_x, res_y, max_depth, e.g.
        mi-bezier render scenes/teapot.xml -o teapot.png -D spp=16 -D res_x=400 -D res_y=300
    The teapot's z axis is up; its patch normals point inward, hence flip_normals.
-->
<scene version="3.0.0">
    <default name="filename" value="../mi_bezier/data/teapot.bpt"/>
    <default name="spp" value="64"/>
    <default name="res_x" value="800"/>
    <default name="res_y" value="600"/>
    <default name="max_depth" value="8"/>

    <integrator type="path">
        <integer name="max_depth" value="$max_depth"/>
    </integrator>

    <sensor type="perspective">
        <float name="fov" value="40"/>
        <string name="fov_axis" value="x"/>
        <transform name="to_world">
            <lookat origin="2.2, -10.5, 5.2" target="0.3, 0, 1.35" up="0, 0, 1"/>
        </transform>
        <sampler type="independent">
            <integer name="sample_count" value="$spp"/>
        </sampler>
        <film type="hdrfilm">
            <integer name="width" value="$res_x"/>
            <integer name="height" value="$res_y"/>
            <rfilter type="gaussian"/>
        </film>
    </sensor>

    <!-- ==== Lights: a large soft key, a fill, and a faint ambient ==== -->

    <emitter type="constant">
        <rgb name="radiance" value="0.06, 0.065, 0.075"/>
    </emitter>

    <shape type="rectangle">
        <transform name="to_world">
            <scale x="3" y="3"/>
            <lookat origin="-6, -5, 9" target="0, 0, 1.2" up="0, 0, 1"/>
        </transform>
        <emitter type="area">
            <rgb name="radiance" value="9, 8.7, 8.3"/>
        </emitter>
        <bsdf type="diffuse">
            <rgb name="reflectance" value="0"/>
        </bsdf>
    </shape>

    <shape type="rectangle">
        <transform name="to_world">
            <scale x="1.5" y="2.5"/>
            <lookat origin="8, -4, 4" target="0, 0, 1.2" up="0, 0, 1"/>
        </transform>
        <emitter type="area">
            <rgb name="radiance" value="3.5, 3.8, 4.2"/>
        </emitter>
        <bsdf type="diffuse">
            <rgb name="reflectance" value="0"/>
        </bsdf>
    </shape>

    <!-- ==== Studio sweep (a mi_bezier model) ==== -->

    <shape type="bezier">
        <string name="filename" value="models/backdrop.bpt"/>
        <transform name="to_world">
            <scale value="2"/>
            <translate y="7"/>
        </transform>
        <bsdf type="roughplastic">
            <rgb name="diffuse_reflectance" value="0.3, 0.36, 0.44"/>
            <float name="alpha" value="0.3"/>
        </bsdf>
    </shape>

    <!-- ==== The teapot ==== -->

    <shape type="bezier">
        <string name="filename" value="$filename"/>
        <boolean name="flip_normals" value="true"/>
        <bsdf type="roughplastic">
            <rgb name="diffuse_reflectance" value="0.82, 0.8, 0.75"/>
            <float name="alpha" value="0.06"/>
        </bsdf>
    </shape>
</scene>
